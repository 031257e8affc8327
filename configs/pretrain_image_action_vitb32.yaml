# Table 1, ViT-B-32, stage 1 (image-action): batch 64 pairs.
base: _base_pretrain.yaml
stage: image-action
batch_size: 64
output_dir: outputs/pretrain_image_action_vitb32
model:
  clip_model_name: ViT-B-32
  clip_pretrained: openai
