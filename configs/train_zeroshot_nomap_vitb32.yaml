# Table 2: zero-shot CLIP ViT-B-32 backbone, use_map=false.
base: _base_train.yaml
stage: train
output_dir: outputs/train_zeroshot_nomap_vitb32
model:
  clip_model_name: ViT-B-32
  clip_pretrained: openai
  use_map: false
