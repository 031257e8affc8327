# Table 2: contrastive-aligned (image-action pre-trained) ViT-B-32 backbone, use_map=true.
# Run configs/pretrain_image_action_vitb32.yaml first.
base: _base_train.yaml
stage: train
init_from: outputs/pretrain_image_action_vitb32
output_dir: outputs/train_contrastive_map_vitb32
model:
  use_map: true
