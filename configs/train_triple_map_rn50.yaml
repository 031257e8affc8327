# End-to-end training on the triple-aligned rn50 backbone (with map). Run configs/pretrain_triple_rn50.yaml first.
base: _base_train.yaml
stage: train
init_from: outputs/pretrain_triple_rn50
output_dir: outputs/train_triple_map_rn50
model:
  use_map: true
