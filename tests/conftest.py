"""Shared fixtures."""

from __future__ import annotations

import copy
import io
import os

import pytest
from liam_hf.modeling.configuration_liam import LiamConfig

os.environ.setdefault("HF_HUB_OFFLINE", "1")

#: A tiny open_clip model config for fast tests: a 1-layer ViT (vision width a multiple of head_width 64,
#: 2 patches of 16 px per side) and a 1-layer text tower over the real 49,408-token vocabulary and
#: context length 77, so the processor's tokenizer fits it.
TINY_CLIP_CONFIG = {
    "embed_dim": 32,
    "vision_cfg": {"image_size": 32, "layers": 1, "width": 64, "patch_size": 16},
    "text_cfg": {"context_length": 77, "vocab_size": 49408, "width": 32, "heads": 2, "layers": 1},
}


def tiny_liam_config(**overrides: object) -> LiamConfig:
    """A small LiamConfig over TINY_CLIP_CONFIG (hidden 32, 4 heads); keyword arguments override fields."""
    kwargs = {
        "clip_model_name": "tiny",
        "clip_model_config": copy.deepcopy(TINY_CLIP_CONFIG),
        "hidden_size": 32,
        "num_attention_heads": 4,
        "intermediate_size": 64,
        "adapter_hidden_size": 16,
        **overrides,
    }
    return LiamConfig(**kwargs)


@pytest.fixture(autouse=True, scope="session")
def _text_cache_in_tmp(tmp_path_factory: pytest.TempPathFactory) -> None:
    """The text-feature cache of every test run lives in the session's temporary folder, not ~/.cache."""
    os.environ["LIAM_HF_TEXT_CACHE"] = str(tmp_path_factory.mktemp("text_cache"))


@pytest.fixture
def tiny_clip_config() -> dict:
    """A fresh copy of TINY_CLIP_CONFIG (an open_clip model config dict)."""
    return copy.deepcopy(TINY_CLIP_CONFIG)


class Terminal(io.StringIO):
    """A captured stderr that says it is a terminal (tqdm's ``disable=None`` shows bars only on one)."""

    def isatty(self) -> bool:
        return True
