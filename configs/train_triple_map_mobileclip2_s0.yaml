# End-to-end training on the triple-aligned mobileclip2_s0 backbone (with map). Run configs/pretrain_triple_mobileclip2_s0.yaml first.
base: _base_train.yaml
stage: train
init_from: outputs/pretrain_triple_mobileclip2_s0
output_dir: outputs/train_triple_map_mobileclip2_s0
model:
  use_map: true
