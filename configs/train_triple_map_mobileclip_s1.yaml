# End-to-end training on the triple-aligned mobileclip_s1 backbone (with map). Run configs/pretrain_triple_mobileclip_s1.yaml first.
base: _base_train.yaml
stage: train
init_from: outputs/pretrain_triple_mobileclip_s1
output_dir: outputs/train_triple_map_mobileclip_s1
model:
  use_map: true
