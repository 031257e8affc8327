"""Validation during training (eval_steps).

Metrics logged per step, each loss term logged, the best model kept in <output_dir>/best with its metrics, and
the best model really scores what was recorded.
"""

from __future__ import annotations

import json

import pytest
from training_utils import read_log, synthetic_root, tiny_train_config

from liam_hf.config_files import ConfigError
from liam_hf.evaluation.validation import Validator
from liam_hf.loading import load_model
from liam_hf.training.trainer import train


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    return synthetic_root(tmp_path_factory)


def test_eval_steps_log_metrics_and_keep_the_best_model(synth, tmp_path):
    cfg = tiny_train_config(synth, tmp_path / "run", max_steps=4, eval_steps=2, eval_split="valid_seen")
    validator = Validator(str(synth), "valid_seen", max_frames=cfg.max_frames, mixed_precision="no")
    out = train(cfg, validator=validator)
    log = read_log(out)
    evals = [r for r in log if "eval/macro_f1" in r]
    assert [r["step"] for r in evals] == [2, 4]
    steps = [r for r in log if "loss" in r]
    assert all({"loss_action", "loss_object", "loss_progress"} <= set(r) for r in steps), steps[0]
    best = json.loads((out / "best" / "eval_metrics.json").read_text())
    top = max(evals, key=lambda r: r["eval/macro_f1"])
    assert best["step"] == top["step"] and best["macro_f1"] == pytest.approx(top["eval/macro_f1"])
    _, model, processor, _ = load_model(str(out / "best"))
    assert validator(model, processor)["macro_f1"] == pytest.approx(best["macro_f1"], abs=1e-9)


def test_eval_steps_only_for_action_prediction(synth, tmp_path):
    with pytest.raises(ConfigError, match="eval_steps"):
        tiny_train_config(synth, tmp_path, stage="triple", eval_steps=2)
    with pytest.raises(ConfigError, match="eval_steps"):
        tiny_train_config(synth, tmp_path, eval_steps=-1)
