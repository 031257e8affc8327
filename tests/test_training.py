"""Training: config loading, atomic checkpoints, data order, schedule, and the stages on synthetic data."""

from __future__ import annotations

import json
import math

import pytest

from liam_hf.training.checkpoint import (
    CheckpointError,
    check_resumable,
    latest_checkpoint,
    list_checkpoints,
    read_checkpoint,
    write_checkpoint,
)
from liam_hf.training.config import STAGE_DEFAULTS, ConfigError, EvalConfig, TrainConfig, load_config
from liam_hf.training.trainer import BatchPlan, cosine_lambda

# --- configs -----------------------------------------------------------------------------------------


def test_stage_defaults_are_the_authors(tmp_path):
    cfg = load_config(TrainConfig, overrides={"stage": "image-action", "data_source": "x"})
    assert (cfg.learning_rate, cfg.weight_decay, cfg.batch_size) == (5e-4, 0.2, 64)
    cfg = load_config(TrainConfig, overrides={"stage": "triple"})
    assert cfg.batch_size == 3
    cfg = load_config(TrainConfig, overrides={"stage": "train"})
    assert (cfg.learning_rate, cfg.min_learning_rate, cfg.batch_size, cfg.num_epochs) == (1e-4, 1e-5, 16, 21)
    assert STAGE_DEFAULTS["train"]["num_epochs"] == 21


def test_file_then_overrides_with_base(tmp_path):
    (tmp_path / "base.yaml").write_text("stage: train\nbatch_size: 4\nmodel:\n  use_map: false\n  hidden_size: 64\n")
    (tmp_path / "exp.yaml").write_text("base: base.yaml\nlearning_rate: 0.001\nmodel:\n  hidden_size: 32\n")
    cfg = load_config(TrainConfig, tmp_path / "exp.yaml", {"batch_size": 2, "model": {"dropout": 0.0}})
    assert cfg.batch_size == 2 and cfg.learning_rate == 0.001
    assert cfg.model == {"use_map": False, "hidden_size": 32, "dropout": 0.0}


@pytest.mark.parametrize("text, match", [
    ("stage: train\nlearnin_rate: 0.1\n", "unknown key"),
    ("stage: train\nbatch_size: '16'\n", "'batch_size'.*must be int"),
    ("stage: train\nbatch_size: 2.5\n", "must be int"),
    ("stage: train\nstreaming: 1\n", "must be bool"),
    ("stage: pretrain\n", "'stage'"),
    ("stage: train\nmodel:\n  hiden_size: 3\n", "unknown model option 'hiden_size'"),
    ("stage: train\nmodel:\n  use_map: 'yes'\n", "model option 'use_map'.*bool"),
    ("stage: train\nbatch_size: 0\n", "batch_size must be >= 1"),
    ("- a\n- b\n", "mapping"),
])
def test_bad_config_is_a_clear_error(tmp_path, text, match):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=match):
        load_config(TrainConfig, path)


def test_bad_override_names_the_key():
    with pytest.raises(ConfigError, match="unknown key"):
        load_config(EvalConfig, overrides={"split": "valid_seen"})
    with pytest.raises(ConfigError, match="'splits'"):
        load_config(EvalConfig, overrides={"splits": "valid_seen"})


def test_every_shipped_config_loads():
    from pathlib import Path

    from liam_hf.training.config import CONFIG_CLASSES, read_config_file

    files = sorted(Path(__file__).resolve().parents[1].glob("configs/*.yaml"))
    assert files, "configs/ is empty"
    for f in files:
        if f.name.startswith("_"):
            continue
        data = read_config_file(f)
        command = data.get("stage", "train")
        cls = CONFIG_CLASSES["train" if command in ("train", "image-action", "triple") else command]
        load_config(cls, f)


# --- checkpoints ---------------------------------------------------------------------------------------


def _writer(payload: str):
    def save(d):
        (d / "state.txt").write_text(payload)
    return save


def test_checkpoint_is_atomic(tmp_path):
    write_checkpoint(tmp_path, 2, _writer("two"), {"step": 2}, {"stage": "train"})
    assert latest_checkpoint(tmp_path).name == "checkpoint-2"

    def crash(d):
        (d / "state.txt").write_text("partial")
        raise KeyboardInterrupt("killed while saving")

    with pytest.raises(KeyboardInterrupt):
        write_checkpoint(tmp_path, 4, crash, {"step": 4}, {"stage": "train"})
    # the interrupted save left no checkpoint-4, only a temporary folder that is ignored
    assert [p.name for p in list_checkpoints(tmp_path)] == ["checkpoint-2"]
    assert (tmp_path / ".tmp-checkpoint-4").exists()
    state, config = read_checkpoint(latest_checkpoint(tmp_path))
    assert state == {"step": 2} and config == {"stage": "train"}
    # the next save cleans the leftover and keeps only `keep` checkpoints
    write_checkpoint(tmp_path, 6, _writer("six"), {"step": 6}, {"stage": "train"}, keep=1)
    assert not (tmp_path / ".tmp-checkpoint-4").exists()
    assert [p.name for p in list_checkpoints(tmp_path)] == ["checkpoint-6"]


def test_checkpoint_from_another_run_is_refused(tmp_path):
    with pytest.raises(CheckpointError, match="not found"):
        read_checkpoint(tmp_path / "nope")
    (tmp_path / "random").mkdir()
    with pytest.raises(CheckpointError, match="not a complete liam checkpoint"):
        read_checkpoint(tmp_path / "random")
    with pytest.raises(CheckpointError, match="hidden_size"):
        check_resumable({"stage": "train", "model": {"hidden_size": 64}},
                        {"stage": "train", "model": {"hidden_size": 32}}, "ckpt")


# --- data order and schedule ------------------------------------------------------------------------------


def test_plan_is_independent_of_process_count():
    units = list(range(37))
    one = BatchPlan(units, batch_size=4, accumulation=2, world_size=1, seed=3)
    two = BatchPlan(units, batch_size=4, accumulation=1, world_size=2, seed=3)
    assert one.steps_per_epoch == two.steps_per_epoch == math.ceil(37 / 8)
    for step in range(12):  # crosses epochs
        a = one.micro_batch(step, 0, 0) + one.micro_batch(step, 0, 1)
        b = two.micro_batch(step, 0, 0) + two.micro_batch(step, 1, 0)
        assert a == b
    # one epoch covers every unit (the last global batch wraps around)
    seen = {u for s in range(one.steps_per_epoch) for m in (0, 1) for u in one.micro_batch(s, 0, m)}
    assert seen == set(units)
    # a new epoch reshuffles
    assert one.micro_batch(0, 0, 0) != one.micro_batch(one.steps_per_epoch, 0, 0)


def test_cosine_schedule():
    fn = cosine_lambda(total_steps=100, warmup_steps=10, min_ratio=0.1)
    assert fn(0) == pytest.approx(0.1) and fn(9) == pytest.approx(1.0)
    assert fn(10) == pytest.approx(1.0)
    assert fn(55) == pytest.approx(0.1 + 0.9 * 0.5)
    assert fn(100) == pytest.approx(0.1)
    values = [fn(s) for s in range(10, 101)]
    assert all(a >= b for a, b in zip(values, values[1:]))


def test_saved_config_round_trips(tmp_path):
    from liam_hf.training.config import save_config

    cfg = load_config(TrainConfig, overrides={"stage": "triple", "model": {"hidden_size": 64}})
    save_config(cfg, tmp_path / "c.json")
    back = load_config(TrainConfig, overrides=json.loads((tmp_path / "c.json").read_text()))
    assert back == cfg
