"""LIAM model code (DESIGN 1, 3): self-contained, copied beside saved weights as remote code."""

from .configuration_liam import LiamConfig
from .modeling_liam import (
    LiamActionOutput,
    LiamCache,
    LiamContrastiveOutput,
    LiamForActionPrediction,
    LiamForContrastivePretraining,
    LiamPreTrainedModel,
)

__all__ = [
    "LiamActionOutput",
    "LiamCache",
    "LiamConfig",
    "LiamContrastiveOutput",
    "LiamForActionPrediction",
    "LiamForContrastivePretraining",
    "LiamPreTrainedModel",
]
