"""Shared fixtures."""

from __future__ import annotations

import copy
import os

import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")

#: A tiny open_clip model config for fast tests: a 1-layer ViT (vision width a multiple of head_width 64,
#: 2 patches of 16 px per side) and a 1-layer text tower over the real 49,408-token vocabulary and
#: context length 77, so the processor's tokenizer fits it.
TINY_CLIP_CONFIG = {
    "embed_dim": 32,
    "vision_cfg": {"image_size": 32, "layers": 1, "width": 64, "patch_size": 16},
    "text_cfg": {"context_length": 77, "vocab_size": 49408, "width": 32, "heads": 2, "layers": 1},
}


@pytest.fixture
def tiny_clip_config() -> dict:
    """A fresh copy of TINY_CLIP_CONFIG (an open_clip model config dict)."""
    return copy.deepcopy(TINY_CLIP_CONFIG)
