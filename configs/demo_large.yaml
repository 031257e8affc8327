# liam demo at twice the trials and floor plans and three times the steps of configs/demo.yaml (about 11
# minutes on 2 cores; benchmarks/BENCHMARKS.md, "A larger demo"): liam demo --config configs/demo_large.yaml
out: demo_large_out
num_train: 1280
num_valid: 40
num_floor_plans: 96
seed: 0
image_action_steps: 600
triple_steps: 600
train_steps: 6000
train_batch_size: 8
train_learning_rate: 1.0e-3
use_map: false
mixed_precision: auto  # bf16 only where the hardware runs it natively, else fp32
