# Table 2: triple-aligned ViT-B-32 backbone, use_map=false. Run configs/pretrain_triple_vitb32.yaml first.
base: _base_train.yaml
stage: train
init_from: outputs/pretrain_triple_vitb32
output_dir: outputs/train_triple_nomap_vitb32
model:
  use_map: false
