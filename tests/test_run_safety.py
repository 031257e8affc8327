"""Run folders and checkpoints under a careless user and a tampered file (issue 14 items 1, 6, 10).

- `--resume` unpickles nothing: checkpoints are safetensors + JSON, and a folder holding any other file
  (a planted `custom_checkpoint_0.pkl`) or a malformed one is refused naming the file, before it is read.
- A folder holding a run is refused unless `resume` or `overwrite`; a live run's lock names its holder; a
  dead holder's lock is taken over; an interrupted final save never pairs a new config with old weights.
- An output folder that is a file fails before any computation, naming it.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import pickle
import shutil
import socket
import subprocess
import sys

import pytest
import torch
from conftest import tiny_liam_config
from safetensors.torch import load_file, save_file
from training_utils import read_log, synthetic_root, tiny_train_config

from liam_hf.config_files import ConfigError, load_config
from liam_hf.loading import CheckpointError, read_model_folder
from liam_hf.training import trainer
from liam_hf.training.checkpoint import (
    TrainingState,
    checkpoint_files,
    list_checkpoints,
    load_training_state,
    read_checkpoint,
)
from liam_hf.training.run_folder import LOCK_FILE, save_model_atomically
from liam_hf.training.trainer import build_model, train

#: two steps with a checkpoint after each; fp32 so that bit-equality does not hinge on bf16 kernels
BASE = {
    "max_steps": 2,
    "save_steps": 1,
    "batch_size": 2,
    "mixed_precision": "no",
    "model": {"use_map": False},
}


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    return synthetic_root(tmp_path_factory)


@pytest.fixture(scope="module")
def stopped(synth, tmp_path_factory):
    """A run stopped after step 1 (checkpoint-1 only); tests work on copies."""
    out = tmp_path_factory.mktemp("stopped") / "run"
    train(tiny_train_config(synth, out, stop_after_steps=1, **BASE))
    return out


@pytest.fixture(scope="module")
def full(synth, tmp_path_factory):
    """The same run, uninterrupted."""
    return train(tiny_train_config(synth, tmp_path_factory.mktemp("full") / "run", **BASE))


def _copy(src, tmp_path):
    dst = tmp_path / "run"
    shutil.copytree(src, dst)
    return dst


def _digests(folder):
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def _same_weights(a, b):
    wa, wb = load_file(str(a / "model.safetensors")), load_file(str(b / "model.safetensors"))
    return set(wa) == set(wb) and all(torch.equal(wa[k], wb[k]) for k in wa)


# --- item 1: no pickle on --resume ---------------------------------------------------------------------


def test_checkpoint_holds_only_safetensors_and_json(stopped):
    ckpt = stopped / "checkpoint-1"
    assert {p.name for p in ckpt.iterdir()} == checkpoint_files(1, scaler=False)
    assert all(p.suffix in (".safetensors", ".json") for p in ckpt.iterdir())


class _Payload:
    """Unpickling this runs a shell command (what a planted pickle in a shared checkpoint would do)."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_planted_pickle_is_refused_and_never_run(stopped, synth, tmp_path):
    run = _copy(stopped, tmp_path)
    marker = tmp_path / "payload-ran"
    (run / "checkpoint-1" / "custom_checkpoint_0.pkl").write_bytes(pickle.dumps(_Payload(marker)))
    with pytest.raises(CheckpointError, match="custom_checkpoint_0.pkl"):
        train(tiny_train_config(synth, run, resume="latest", **BASE))
    assert not marker.exists()
    # a pickle in place of a file liam writes is refused too, naming it
    (run / "checkpoint-1" / "custom_checkpoint_0.pkl").unlink()
    (run / "checkpoint-1" / "optimizer.safetensors").write_bytes(pickle.dumps(_Payload(marker)))
    with pytest.raises(CheckpointError, match="optimizer.safetensors"):
        train(tiny_train_config(synth, run, resume="latest", **BASE))
    assert not marker.exists()


def test_resume_unpickles_nothing_and_equals_the_uninterrupted_run(
    stopped, full, synth, tmp_path, monkeypatch
):
    run = _copy(stopped, tmp_path)

    def refuse(*args, **kwargs):
        raise AssertionError("something was unpickled during --resume")

    monkeypatch.setattr(torch, "load", refuse)
    monkeypatch.setattr(pickle, "load", refuse)
    monkeypatch.setattr(pickle, "loads", refuse)
    train(tiny_train_config(synth, run, resume="latest", **BASE))
    monkeypatch.undo()
    assert _same_weights(full, run)
    assert read_log(run) and [r["loss"] for r in read_log(run)] == [r["loss"] for r in read_log(full)]


def _tamper_json(name, edit):
    def apply(ckpt):
        path = ckpt / name
        path.write_text(json.dumps(edit(json.loads(path.read_text()))))

    return apply


def _odd_tensor(ckpt):
    from safetensors import safe_open

    path = str(ckpt / "optimizer.safetensors")
    with safe_open(path, "pt") as fh:
        meta = fh.metadata()
    tensors = load_file(path)
    key = next(k for k in tensors if k.endswith("exp_avg"))
    tensors[key] = torch.zeros(3, 3, 3)
    save_file(tensors, path, metadata=meta)


@pytest.mark.parametrize(
    "tamper, match",
    [
        (_tamper_json("rng_state_0.json", lambda d: {**d, "torch": [999] * 8}), "rng_state_0.json"),
        (_tamper_json("rng_state_0.json", lambda d: {**d, "extra": 1}), "rng_state_0.json"),
        (_tamper_json("scheduler.json", lambda d: {**d, "base_lrs": "0.1"}), "scheduler.json.*base_lrs"),
        (_tamper_json("scheduler.json", lambda d: {**d, "__class__": "x"}), "scheduler.json"),
        (_odd_tensor, "optimizer.safetensors.*shape"),
        (lambda c: (c / "model.safetensors").write_bytes(b"\x00" * 64), "model.safetensors"),
    ],
)
def test_malformed_state_is_refused_naming_the_file(stopped, synth, tamper, match, tmp_path):
    ckpt = _copy(stopped, tmp_path) / "checkpoint-1"
    tamper(ckpt)
    cfg = tiny_train_config(synth, tmp_path / "x", **BASE)
    torch.manual_seed(0)
    model, _ = build_model(cfg)
    optimizer, scheduler = trainer._optimizer(cfg, model, 2)
    state, _ = read_checkpoint(ckpt)
    with pytest.raises(CheckpointError, match=match):
        load_training_state(ckpt, state, TrainingState(model, optimizer, scheduler), rank=0)


@pytest.mark.parametrize(
    "tamper, match",
    [
        (lambda c: (c / "scheduler.json").unlink(), "scheduler.json is missing"),
        (lambda c: (c / "optimizer.bin").write_bytes(b"x"), "optimizer.bin"),
        (_tamper_json("trainer_state.json", lambda d: {**d, "world_size": 10**9}), "world_size"),
        (_tamper_json("trainer_state.json", lambda d: {**d, "step": 99}), "past total_steps"),
    ],
)
def test_foreign_or_incomplete_checkpoint_is_refused(stopped, tamper, match, tmp_path):
    ckpt = _copy(stopped, tmp_path) / "checkpoint-1"
    tamper(ckpt)
    with pytest.raises(CheckpointError, match=match):
        read_checkpoint(ckpt)


# --- item 6: one run per folder, a lock, an atomic final save -----------------------------------------------


def test_rerun_into_a_run_is_refused_unless_resume_or_overwrite(stopped, synth, tmp_path):
    run = _copy(stopped, tmp_path)
    before = _digests(run)
    with pytest.raises(ConfigError, match="not empty.*--resume.*--overwrite"):
        train(tiny_train_config(synth, run, **BASE))
    assert _digests(run) == before  # untouched
    with pytest.raises(ConfigError, match="resume and overwrite"):
        tiny_train_config(synth, run, resume="latest", overwrite=True, **BASE)
    train(tiny_train_config(synth, run, overwrite=True, seed=1, **BASE))
    # replaced: the checkpoints and the log are the new run's only, and no lock is left behind
    assert [p.name for p in list_checkpoints(run)] == ["checkpoint-1", "checkpoint-2"]
    assert {read_checkpoint(c)[1]["seed"] for c in list_checkpoints(run)} == {1}
    assert [r["step"] for r in read_log(run)] == [1, 2]
    assert not (run / LOCK_FILE).exists()


def _lock(run, pid, host=None):
    run.mkdir(parents=True, exist_ok=True)
    info = {"pid": pid, "host": host or socket.gethostname(), "started": "2026-01-01T00:00:00+00:00"}
    (run / LOCK_FILE).write_text(json.dumps(info))


def test_a_live_run_holds_its_folder_and_a_dead_ones_lock_is_taken_over(synth, tmp_path, monkeypatch, caplog):
    run = tmp_path / "run"
    holder = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"])
    try:
        _lock(run, holder.pid)
        with pytest.raises(ConfigError, match=f"in use by a running process: pid {holder.pid}"):
            train(tiny_train_config(synth, run, **BASE))
    finally:
        holder.kill()
        holder.wait()
    _lock(tmp_path / "elsewhere", 1, host="another-host")
    with pytest.raises(ConfigError, match="locked by pid 1 on host another-host"):
        train(tiny_train_config(synth, tmp_path / "elsewhere", **BASE))

    seen = []
    loop = trainer._loop

    def spy(run_, batches):  # while the run lives, the lock names this process
        seen.append(json.loads((run / LOCK_FILE).read_text()))
        return loop(run_, batches)

    monkeypatch.setattr(trainer, "_loop", spy)
    with caplog.at_level(logging.WARNING):
        train(tiny_train_config(synth, run, **BASE))  # the holder is dead now: its lock is stale
    assert f"pid {holder.pid}" in caplog.text and "stale" in caplog.text
    assert seen[0]["pid"] == os.getpid() and seen[0]["host"] == socket.gethostname() and seen[0]["started"]
    assert not (run / LOCK_FILE).exists() and (run / "model.safetensors").is_file()


def test_interrupted_final_save_never_pairs_a_new_config_with_old_weights(tmp_path, monkeypatch):
    from liam_hf.modeling.modeling_liam import LiamForActionPrediction

    torch.manual_seed(0)
    old = LiamForActionPrediction(tiny_liam_config(hidden_size=32))
    new = LiamForActionPrediction(tiny_liam_config(hidden_size=64, intermediate_size=32))
    model = tmp_path / "model"
    save_model_atomically(model, old.save_pretrained)
    real_replace, real_unlink = os.replace, os.unlink
    calls = {"n": 0, "kill_at": None}

    def counting(real):
        def op(*args, **kwargs):
            calls["n"] += 1
            if calls["n"] == calls["kill_at"]:
                raise KeyboardInterrupt("killed during the final save")
            return real(*args, **kwargs)

        return op

    def save_new(folder):
        new.save_pretrained(folder)
        calls["n"] = 0  # count only the swap's renames and removals

    monkeypatch.setattr(os, "replace", counting(real_replace))
    monkeypatch.setattr(os, "unlink", counting(real_unlink))
    trial = tmp_path / "trial"
    shutil.copytree(model, trial)
    save_model_atomically(trial, save_new)
    total = calls["n"]
    assert total >= 3
    for kill_at in range(1, total + 1):
        shutil.rmtree(trial)
        shutil.copytree(model, trial)
        calls["kill_at"] = kill_at
        with pytest.raises(KeyboardInterrupt):
            save_model_atomically(trial, save_new)
        calls["kill_at"] = None
        if (trial / "config.json").exists():  # a model that loads is entirely old or entirely new
            loaded = LiamForActionPrediction.from_pretrained(trial)
            assert loaded.config.hidden_size in (32, 64)
        else:
            with pytest.raises(CheckpointError, match="no config.json"):
                read_model_folder(trial)
    save_model_atomically(trial, new.save_pretrained)  # the next save completes
    assert LiamForActionPrediction.from_pretrained(trial).config.hidden_size == 64


# --- item 10: output folders that cannot be written fail first -------------------------------------------


def test_output_folder_that_is_a_file_fails_before_any_work(synth, tmp_path, monkeypatch):
    from liam_hf.evaluation import evaluate as evaluation
    from liam_hf.evaluation.config import EvalConfig, PredictConfig

    def never(*args, **kwargs):
        raise AssertionError("work started before the output folder was checked")

    monkeypatch.setattr(evaluation, "load_model", never)
    monkeypatch.setattr(trainer, "load_rows", never)
    blocker = tmp_path / "results.txt"
    blocker.write_text("not a folder")
    for out, match in ((blocker, "is a file"), (blocker / "sub", "lies under the file")):
        cfg = load_config(
            EvalConfig, overrides={"model_path": "m", "data_source": str(synth), "output_dir": str(out)}
        )
        with pytest.raises(ConfigError, match=f"output_dir .*results.txt.* {match}"):
            evaluation.evaluate(cfg)
        with pytest.raises(ConfigError, match=f"output_dir .*results.txt.* {match}"):
            train(tiny_train_config(synth, out, **BASE))
    cfg = load_config(PredictConfig, overrides={"model_path": "m", "output": str(blocker / "p.json")})
    with pytest.raises(ConfigError, match="output .*results.txt"):
        evaluation.predict(cfg)
    if os.geteuid() != 0:  # root writes into read-only folders anyway
        locked = tmp_path / "locked"
        locked.mkdir(mode=0o500)
        cfg = load_config(EvalConfig, overrides={"model_path": "m", "output_dir": str(locked / "eval")})
        with pytest.raises(ConfigError, match="not writable"):
            evaluation.evaluate(cfg)


def test_loading_a_model_folder_runs_none_of_its_code_and_never_prompts(tmp_path):
    """`load_model` uses this package's classes, never the remote code a model folder carries.

    Before the fix, loading the processor in a fresh interpreter asked "Do you wish to run the custom code?
    [y/N]" on the terminal (a "y" would have run the folder's Python). Loading also printed transformers'
    warning about instantiating "a model of type ``" (its tokenizer loader read config.json without LIAM
    registered); the processor now passes the model's config.
    """
    from liam_hf.modeling.modeling_liam import LiamForActionPrediction
    from liam_hf.processing.processing_liam import LiamProcessor

    from liam_hf import hub

    model = LiamForActionPrediction(tiny_liam_config(use_images=False, use_map=False))
    folder = hub.save_model_folder(model, LiamProcessor.from_config(model.config), tmp_path / "model")
    marker = tmp_path / "ran"
    for code in folder.glob("*.py"):  # a stranger's folder: its code leaves a trace if it is ever imported
        code.write_text(f"open({str(marker)!r}, 'w').close()\n" + code.read_text())
    script = "from liam_hf.loading import load_model; load_model(__import__('sys').argv[1]); print('loaded')"
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
    run = subprocess.run(
        [sys.executable, "-c", script, str(folder)],
        capture_output=True,
        text=True,
        stdin=subprocess.DEVNULL,
        env=env,
        timeout=300,
        check=False,
    )
    assert run.returncode == 0, run.stderr
    assert "loaded" in run.stdout
    assert "custom code" not in run.stdout + run.stderr
    assert "instantiate a model of type" not in run.stderr  # the tokenizer is given the model's config
    assert not marker.exists()
