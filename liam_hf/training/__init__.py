"""Training: `TrainConfig`, the accelerate loop of the three stages, checkpoints, the final model folder."""
