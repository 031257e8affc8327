# Table 1, ViT-B-32, stage 2 (triple): batch 3 episodes, alpha 0.8.
base: _base_pretrain.yaml
stage: triple
batch_size: 3
max_frames: 64
output_dir: outputs/pretrain_triple_vitb32
model:
  clip_model_name: ViT-B-32
  clip_pretrained: openai
  triple_alpha: 0.8
