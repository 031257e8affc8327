# Table 1, MobileCLIP2-S0, stage 2 (triple): batch 3 episodes, alpha 0.8.
# The paper's MobileCLIP-S0 has no open_clip 4.3 config; open_clip ships MobileCLIP2-S0 and MobileCLIP-S1,
# the nearest stand-ins (they need timm, which open_clip installs).
base: _base_pretrain.yaml
stage: triple
batch_size: 3
max_frames: 64
output_dir: outputs/pretrain_triple_mobileclip2_s0
model:
  clip_model_name: MobileCLIP2-S0
  clip_pretrained: dfndr2b
  triple_alpha: 0.8
