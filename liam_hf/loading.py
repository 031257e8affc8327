"""The one home of model loading: saved LIAM folders (train / pretrain output) and zero-shot open_clip specs.

Training (`init_from`), evaluation, prediction and the commands all load models through here.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch

from liam_hf.modeling.modeling_liam import LiamForActionPrediction, LiamForContrastivePretraining
from liam_hf.processing.processing_liam import LiamProcessor

#: The run config `liam train` / `liam pretrain` saves beside the final model.
TRAINING_CONFIG_FILE = "training_config.json"


class CheckpointError(ValueError):
    """A saved model folder or training checkpoint that cannot be used.

    Missing, incomplete, or another model's.
    """


def read_model_folder(path: str | Path) -> dict[str, Any]:
    """config.json of a saved LIAM model folder, with a clear error for anything else."""
    path = Path(path)
    cfg_file = path / "config.json"
    if not cfg_file.is_file():
        raise CheckpointError(f"{path} is not a saved model folder (no config.json)")
    cfg = json.loads(cfg_file.read_text(encoding="utf-8"))
    if cfg.get("model_type") != "liam":
        raise CheckpointError(
            f"{path} holds a {cfg.get('model_type')!r} model ({cfg.get('architectures')}), "
            "not a LIAM model (model_type 'liam')"
        )
    return cfg


def model_kind(path: str | Path) -> str:
    """'pretraining' or 'action' for a saved LIAM model folder."""
    archs = read_model_folder(path).get("architectures") or []
    if "LiamForContrastivePretraining" in archs:
        return "pretraining"
    if "LiamForActionPrediction" in archs:
        return "action"
    raise CheckpointError(f"{path}: unknown LIAM architecture {archs}")


ZERO_SHOT_PREFIX = "open_clip:"


def load_model(
    path: str, stage: str | None = None, *, allow_missing_weights: bool = False
) -> tuple[str, torch.nn.Module, Any, dict[str, Any]]:
    """(kind, model, processor, training config) of a saved folder or an `open_clip:<name>[:tag]` spec.

    Strict: a config value out of range, or weights missing, unexpected or mis-shaped, is a CheckpointError
    naming the folder (`allow_missing_weights=True` loads such weights anyway, the missing ones random).
    """
    if path.startswith(ZERO_SHOT_PREFIX):
        name, _, tag = path[len(ZERO_SHOT_PREFIX) :].partition(":")
        model = LiamForContrastivePretraining.from_open_clip(
            name, pretrained=tag or None, pretraining_stage=stage or "triple"
        )
        return "pretraining", model, LiamProcessor.from_config(model.config), {}
    kind = model_kind(path)
    cls = LiamForContrastivePretraining if kind == "pretraining" else LiamForActionPrediction
    try:
        model = cls.from_pretrained(path, allow_missing_weights=allow_missing_weights)
    except (ValueError, OSError) as exc:  # LiamConfig's range checks, strict weights, unreadable files
        raise CheckpointError(f"cannot load the model in {path}: {exc}") from exc
    try:  # this package's own classes, never code from the folder (and never a "run the custom code?" prompt)
        processor = LiamProcessor.from_pretrained(path, trust_remote_code=False, config=model.config)
    except (OSError, ValueError):
        processor = LiamProcessor.from_config(model.config)
    processor.check_config(model.config)  # fail fast: vocabularies, granularity, sizes agree
    train_cfg_file = Path(path) / TRAINING_CONFIG_FILE
    train_cfg = json.loads(train_cfg_file.read_text()) if train_cfg_file.is_file() else {}
    return kind, model, processor, train_cfg
