# liam demo: synthetic mini-ALFRED, a small random-init CLIP, both pre-training stages, end-to-end training,
# evaluation against the action-history baselines (and the model without language / without vision). Offline.
out: demo_out
num_train: 640
num_valid: 40
num_floor_plans: 48
seed: 0
image_action_steps: 200
triple_steps: 200
train_steps: 2000
train_batch_size: 8
train_learning_rate: 1.0e-3
use_map: false
mixed_precision: auto  # bf16 only where the hardware runs it natively, else fp32
