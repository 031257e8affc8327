"""Training: `TrainConfig`, the accelerate loop of the three stages, checkpoints and the final model folder."""
