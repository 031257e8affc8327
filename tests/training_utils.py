"""Shared pieces of the training / evaluation / CLI / distributed tests.

A tiny model config and one synthetic mini-ALFRED per test session.
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

from liam_hf.config_files import load_config
from liam_hf.training.config import TrainConfig

REPO = Path(__file__).resolve().parents[1]
REAL_ALFRED = REPO.parent / "shared" / "alfred"
if not REAL_ALFRED.is_dir():
    REAL_ALFRED = Path("/work/shared/alfred")

#: A tiny LIAM: 1-layer ViT on 32 px frames, 1-layer text tower, 32-wide fusion.
TINY_MODEL: dict[str, Any] = {
    "clip_model_name": "tiny",
    "clip_model_config": {
        "embed_dim": 32,
        "vision_cfg": {"image_size": 32, "layers": 1, "width": 64, "patch_size": 16},
        "text_cfg": {"context_length": 77, "vocab_size": 49408, "width": 32, "heads": 2, "layers": 1},
    },
    "hidden_size": 32,
    "num_attention_heads": 2,
    "intermediate_size": 32,
    "adapter_hidden_size": 16,
    "max_position_embeddings": 256,
}


def synthetic_root(tmp_path_factory: Any, num_train: int = 12, num_valid: int = 4) -> Path:
    """A synthetic mini-ALFRED generated once per session (shared by the test modules)."""
    from liam_hf.synthetic import generate_synthetic_alfred

    root = tmp_path_factory.getbasetemp() / f"liam_synthetic_{num_train}_{num_valid}"
    if not (root / "json_2.1.0").is_dir():
        generate_synthetic_alfred(root, num_train=num_train, num_valid=num_valid, seed=0)
    return root


def tiny_train_config(data: Path | str, out: Path | str, **overrides: Any) -> TrainConfig:
    """A quick TrainConfig on `data` with the tiny model (overrides win; `model` entries are merged)."""
    model = copy.deepcopy(TINY_MODEL)
    model.update(overrides.pop("model", {}))
    values = {
        "data_source": str(data),
        "output_dir": str(out),
        "model": model,
        "batch_size": 4,
        "max_steps": 4,
        "max_frames": 8,
        "save_steps": 0,
        "logging_steps": 1,
        "log_with": "none",
        "progress_bar": False,
    }
    values.update(overrides)
    return load_config(TrainConfig, overrides=values)


def read_log(out: Path | str) -> list[dict]:
    """The per-step training log (train_log.jsonl)."""
    import json

    return [json.loads(line) for line in (Path(out) / "train_log.jsonl").read_text().splitlines()]
