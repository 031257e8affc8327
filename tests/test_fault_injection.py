"""Fault injection: kill -9 training, the Parquet build and the feature-cache build at seeded random points.

Each command runs in a forked child process (the parent's imports are reused, so a kill point costs a
fraction of a second of start-up). An audit hook in the child counts the file-system operations it makes
under the watched folder (opening a file for writing, rename, remove, mkdir, rmtree, link) and sends itself
SIGKILL just before the k-th one: the disk is left exactly as a kill at that instant leaves it. An
uninterrupted child run first records the whole sequence of operations; the kill points are drawn from it
with a fixed seed, spread over each phase (training steps and checkpoints, the final model save, the feature
cache, the Parquet shards). After each kill:

- nothing half-written looks complete: every `checkpoint-*` passes `read_checkpoint` and its tensors load,
  a `config.json` in the run folder belongs to a complete final model, a feature cache that has its info
  file loads with every row, a Parquet `--out` folder that exists holds every row;
- the resumed run (`--resume latest`, or `--overwrite` when no checkpoint was complete yet) or the rebuild
  finishes and its output equals the uninterrupted run's bit for bit (weights, log, shards).
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing
import os
import random
import shutil
import signal
import sys
import traceback
from collections.abc import Callable
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file
from training_utils import REPO, TINY_MODEL, synthetic_root

from liam_hf.config_files import load_config
from liam_hf.training.checkpoint import list_checkpoints, read_checkpoint
from liam_hf.training.config import TrainConfig

SEED = 14
WRITE_FLAGS = os.O_WRONLY | os.O_RDWR | os.O_CREAT | os.O_APPEND | os.O_TRUNC
PATH_EVENTS = {"os.rename", "os.remove", "os.mkdir", "os.rmdir", "shutil.rmtree", "os.link", "os.truncate"}


# --- running a command in a child that kills itself -------------------------------------------------------


def _child(target: Callable[[], None], watch: str, kill_at: int | None, record: str | None) -> None:
    events: list[str] = []

    def hook(event: str, args: tuple) -> None:
        if event == "open":
            path, mode, flags = args
            writing = (mode is not None and any(c in mode for c in "wax+")) or bool(
                (flags or 0) & WRITE_FLAGS
            )
            if not writing:
                return
        elif event not in PATH_EVENTS:
            return
        else:
            path = args[0]
        if isinstance(path, int):
            return
        path = os.fsdecode(path)
        if not path.startswith(watch):
            return
        events.append(f"{event} {path[len(watch) :]}")
        if len(events) == kill_at:
            os.kill(os.getpid(), signal.SIGKILL)

    sys.addaudithook(hook)
    target()
    if record:
        Path(record).write_text(json.dumps(events))


def _run(
    target: Callable[[], None], watch: Path, kill_at: int | None = None, record: Path | None = None
) -> int:
    """Run `target` in a forked child; its exit code (-9 when it was killed)."""

    def main() -> None:
        # a forked child must not use the OpenMP pool the parent created (libgomp is not fork-safe: the
        # child waits forever on the parent's threads); one thread keeps torch out of OpenMP regions
        torch.set_num_threads(1)
        try:
            _child(target, str(watch) + os.sep, kill_at, str(record) if record else None)
        except BaseException:  # noqa: BLE001 (the child reports any failure by its exit code)
            traceback.print_exc()
            os._exit(1)
        os._exit(0)

    proc = multiprocessing.get_context("fork").Process(target=main)
    proc.start()
    proc.join(timeout=300)
    if proc.is_alive():
        proc.kill()
        proc.join()
        return -999
    return proc.exitcode


def _kill_points(events: list[str], phases: dict[str, Callable[[str], bool]], per_phase: int) -> list[int]:
    """Seeded kill points (1-based operation indices), `per_phase` from each phase's operations."""
    rng = random.Random(SEED)
    points: set[int] = set()
    for name, in_phase in phases.items():
        indices = [i + 1 for i, e in enumerate(events) if in_phase(e)]
        assert indices, f"no operations of phase {name!r}: {events[:20]}"
        points.update(rng.sample(indices, min(per_phase, len(indices))))
    return sorted(points)


# --- training and the feature cache -----------------------------------------------------------------------


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    """The synthetic mini-ALFRED, with every import and tokenizer table warm before the children fork."""
    from liam_hf.training.trainer import build_model

    root = synthetic_root(tmp_path_factory)
    build_model(_train_cfg(root, tmp_path_factory.getbasetemp() / "warm"))
    return root


def _train_cfg(data: Path, out: Path, **extra) -> TrainConfig:
    values = {
        "data_source": str(data),
        "output_dir": str(out),
        "model": {**TINY_MODEL, "use_map": False},
        "batch_size": 2,
        "max_episodes": 4,
        "max_frames": 4,
        "max_steps": 3,
        "save_steps": 1,
        "save_total_limit": 2,
        "learning_rate": 1e-3,
        "mixed_precision": "no",
        "use_feature_cache": "always",
        "logging_steps": 1,
        "log_with": "none",
        "progress_bar": False,
        **extra,
    }
    return load_config(TrainConfig, overrides=values)


def _training(data: Path, out: Path, **extra) -> Callable[[], None]:
    def target() -> None:
        from liam_hf.training.trainer import train

        train(_train_cfg(data, out, **extra))

    return target


def _check_nothing_half_written_looks_complete(run: Path, num_rows: int) -> None:
    from liam_hf.data.feature_cache import load_feature_cache, read_cache_info
    from liam_hf.loading import load_model

    for ckpt in list_checkpoints(run):
        read_checkpoint(ckpt)  # exactly the expected files
        for name in ("model.safetensors", "optimizer.safetensors"):
            load_file(str(ckpt / name))
        for p in ckpt.glob("*.json"):
            json.loads(p.read_text())
    if (run / "config.json").exists():
        load_model(str(run))  # strict: a config beside weights it does not fit would fail here
    for cache in (run / "feature_cache").glob("*"):
        if cache.name.startswith(".") or not (cache / "feature_cache.json").exists():
            continue
        info = read_cache_info(cache)
        assert len(load_feature_cache(cache, info["fingerprint"])) == num_rows, cache


def _log(run: Path) -> list[dict]:
    lines = [json.loads(x) for x in (run / "train_log.jsonl").read_text().splitlines()]
    return [{k: v for k, v in r.items() if k != "samples_per_s"} for r in lines]


def test_training_and_feature_cache_survive_kill_9(synth, tmp_path):
    """Killed at seeded points, then resumed or restarted: the result equals the uninterrupted run.

    Points: feature-cache build, steps, checkpoints, final save; the final weights and log are compared.
    """
    ref, record = tmp_path / "ref", tmp_path / "events.json"
    ref.mkdir()
    assert _run(_training(synth, ref / "run"), ref, record=record) == 0
    events = json.loads(record.read_text())
    weights = load_file(str(ref / "run" / "model.safetensors"))
    phases = {
        "feature cache": lambda e: "/feature_cache/" in e,
        "checkpoints": lambda e: "checkpoint-" in e,
        "log": lambda e: "train_log.jsonl" in e,
        "final model": lambda e: ".tmp-model" in e or e.endswith("/config.json"),
    }
    points = _kill_points(events, phases, per_phase=3)
    assert len(points) >= 12, points
    for k in points:
        trial = tmp_path / f"kill-{k}"
        trial.mkdir()
        run = trial / "run"
        assert _run(_training(synth, run), trial, kill_at=k) == -signal.SIGKILL, (k, events[k - 1])
        _check_nothing_half_written_looks_complete(run, num_rows=4)
        again = {"resume": "latest"} if list_checkpoints(run) else {"overwrite": True}
        assert _run(_training(synth, run, **again), trial) == 0, (k, events[k - 1], again)
        resumed = load_file(str(run / "model.safetensors"))
        assert set(resumed) == set(weights), k
        assert all((resumed[n] == weights[n]).all() for n in weights), (k, events[k - 1])
        assert _log(run) == _log(ref / "run"), (k, events[k - 1])
        assert not (run / "run.lock").exists()
        shutil.rmtree(trial)


# --- the Parquet build --------------------------------------------------------------------------------------


def _build(root: Path, out: Path, *extra: str) -> Callable[[], None]:
    def target() -> None:
        import runpy

        sys.argv = [
            "build_alfred.py",
            "--alfred-root",
            str(root),
            "--out",
            str(out),
            "--splits",
            "train",
            "--num-shards",
            "2",
            *extra,
        ]
        try:
            runpy.run_path(str(REPO / "datasets_scripts" / "build_alfred.py"), run_name="__main__")
        except SystemExit as exc:
            if exc.code not in (0, None):
                raise

    return target


def _shard_digests(out: Path) -> dict[str, str]:
    import pyarrow.parquet as pq

    return {
        str(p.relative_to(out)): hashlib.sha256(str(pq.read_table(p).to_pylist()).encode()).hexdigest()
        for p in sorted(out.rglob("*.parquet"))
    }


def test_parquet_build_survives_kill_9(synth, tmp_path):
    """Killed at seeded points, `--out` is absent or complete; the rebuild equals the uninterrupted build."""
    from liam_hf.data.rows import load_rows

    ref, record = tmp_path / "ref", tmp_path / "events.json"
    ref.mkdir()
    assert _run(_build(synth, ref / "out"), ref, record=record) == 0
    events = json.loads(record.read_text())
    expected = _shard_digests(ref / "out")
    num_rows = len(load_rows(str(ref / "out"), "train"))
    points = _kill_points(events, {"build": lambda e: True}, per_phase=8)
    for k in points:
        trial = tmp_path / f"kill-{k}"
        trial.mkdir()
        out = trial / "out"
        assert _run(_build(synth, out), trial, kill_at=k) == -signal.SIGKILL, (k, events[k - 1])
        if out.exists():  # only ever complete
            assert _shard_digests(out) == expected, (k, events[k - 1])
            assert len(load_rows(str(out), "train")) == num_rows
        assert _run(_build(synth, out, "--overwrite"), trial) == 0, (k, events[k - 1])
        assert _shard_digests(out) == expected, (k, events[k - 1])
        shutil.rmtree(trial)
