# liam demo: synthetic mini-ALFRED, a small random-init CLIP, both pre-training stages, end-to-end training,
# evaluation against the action-history baselines. Offline; about 10 minutes on 2 CPU cores.
out: demo_out
num_train: 160
num_valid: 40
seed: 0
pretrain_steps: 60
train_steps: 300
train_batch_size: 8
train_learning_rate: 1.0e-3
use_map: true
mixed_precision: bf16
