"""The run folder of `liam train` / `liam pretrain`.

One run per folder, a lock naming it, an atomic final save.

- A folder that already holds a run is refused unless `resume` (continue it) or `overwrite` (replace it:
  its checkpoints, log and model go; `feature_cache/`, keyed by what it was built from, stays).
- While a run lives, `run.lock` names its holder (pid, host, start time); a second run into the folder is
  refused naming it. A lock left by a process that no longer runs on this host is taken over, with a
  warning that names the dead holder.
- The final model is written into a temporary folder and swapped in file by file with `config.json`
  removed first and put back last, so an interrupted save leaves either the old model, or a folder without
  `config.json` that no loader takes for a model, or the new model; never a new config beside old weights.
"""

from __future__ import annotations

import datetime
import json
import logging
import os
import shutil
import socket
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from liam_hf.config_files import ConfigError, check_writable_folder
from liam_hf.training.checkpoint import CHECKPOINT_RE, fsync_dir

logger = logging.getLogger(__name__)

LOCK_FILE = "run.lock"
LOG_FILE = "train_log.jsonl"  # one JSON line per optimisation step (loss, lr, accuracies, throughput)
FEATURE_CACHE_DIR = "feature_cache"
MODEL_TMP = ".tmp-model"
#: what a run writes besides checkpoints and the model (accelerate's tracker logs go to logs/)
BEST_DIR = "best"  # the model of the best validation so far (TrainConfig.eval_steps)
BEST_FILE = "eval_metrics.json"  # its step and metrics, in BEST_DIR
RUN_FILES = (LOG_FILE, "logs", MODEL_TMP, BEST_DIR)
#: the files of a saved model folder (save_pretrained of model and processor, the training config)
MODEL_FILE_PATTERNS = (
    "config.json",
    "model*.safetensors",
    "model.safetensors.index.json",
    "*_liam.py",
    "processor_config.json",
    "preprocessor_config.json",
    "tokenizer*.json",
    "special_tokens_map.json",
    "generation_config.json",
    "training_config.json",
    "README.md",
)


class RunFolderError(ConfigError):
    """An output folder that holds another run, is locked by a live run, or cannot be written."""


def check_run_folder(out: Path, *, resume: bool, overwrite: bool) -> None:
    """Refuse a folder already holding a run unless resuming or overwriting; refuse an unwritable one."""
    check_writable_folder(out, "output_dir")
    if resume or overwrite or not out.is_dir():
        return
    held = sorted(p.name for p in out.iterdir() if p.name != LOCK_FILE and not _is_lock_tmp(p.name))
    if held:
        raise RunFolderError(
            f"output_dir {out} is not empty (holds {', '.join(held[:5])}{', ...' if len(held) > 5 else ''}): "
            "pass --resume to continue that run, --overwrite to replace it, or another --output_dir"
        )


def clear_run(out: Path) -> None:
    """Remove what an earlier run wrote into `out` (checkpoints, logs, model); keep feature_cache/."""
    if not out.is_dir():
        return
    doomed = [
        p for p in out.iterdir() if CHECKPOINT_RE.match(p.name) or p.name.startswith(".tmp-checkpoint-")
    ]
    doomed += [out / name for name in RUN_FILES if (out / name).exists()]
    doomed += _model_files(out)
    if (out / "config.json").exists():  # the model loses its config first: never a half-removed model
        (out / "config.json").unlink()
    for p in doomed:
        if p.is_dir():
            shutil.rmtree(p)
        elif p.exists():
            p.unlink()


def _model_files(folder: Path) -> list[Path]:
    found: set[Path] = set()
    for pattern in MODEL_FILE_PATTERNS:
        found.update(p for p in folder.glob(pattern) if p.is_file())
    return sorted(found)


# --- the lock ------------------------------------------------------------------------------------------


def _is_lock_tmp(name: str) -> bool:
    return name.startswith(f".{LOCK_FILE}.") and name.endswith(".tmp")


def _holder_text(info: dict[str, Any]) -> str:
    return f"pid {info.get('pid')} on host {info.get('host')}, started {info.get('started')}"


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # it exists, owned by someone else
        return True
    return True


def _read_lock(path: Path) -> dict[str, Any] | None:
    try:
        info = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise RunFolderError(
            f"{path}: unreadable run lock ({exc}); if no run is using {path.parent}, delete it"
        ) from exc
    if not isinstance(info, dict) or not isinstance(info.get("pid"), int):
        raise RunFolderError(f"{path}: not a liam run lock; if no run is using {path.parent}, delete it")
    return info


def acquire_lock(out: Path) -> Path:
    """Create `out/run.lock` naming this process; refuse a live holder, take over a dead one's."""
    out.mkdir(parents=True, exist_ok=True)
    lock = out / LOCK_FILE
    host = socket.gethostname()
    for stale in out.glob(f".{LOCK_FILE}.*.tmp"):  # half-written locks of killed runs
        stale.unlink(missing_ok=True)
    tmp = out / f".{LOCK_FILE}.{os.getpid()}.tmp"
    info = {
        "pid": os.getpid(),
        "host": host,
        "started": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "argv": sys.argv,
    }
    tmp.write_text(json.dumps(info, indent=1) + "\n", encoding="utf-8")
    try:
        for _ in range(2):
            try:
                os.link(tmp, lock)  # atomic and exclusive: the lock appears complete or not at all
                return lock
            except FileExistsError:
                _break_stale_lock(lock, host)
        raise RunFolderError(f"{lock}: another run took the lock while this one was starting")
    finally:
        tmp.unlink(missing_ok=True)


def _break_stale_lock(lock: Path, host: str) -> None:
    holder = _read_lock(lock)
    if holder is None:  # released meanwhile
        return
    if holder.get("host") != host:
        raise RunFolderError(
            f"output_dir {lock.parent} is locked by {_holder_text(holder)} ({lock}); if that run is gone, "
            "delete the lock file"
        )
    if _pid_alive(holder["pid"]):
        raise RunFolderError(
            f"output_dir {lock.parent} is in use by a running process: {_holder_text(holder)} ({lock}); "
            "wait for it or use another --output_dir"
        )
    logger.warning("taking over the stale lock %s of %s, which no longer runs", lock, _holder_text(holder))
    lock.unlink(missing_ok=True)


def release_lock(lock: Path) -> None:
    """Remove the lock if this process still holds it."""
    try:
        holder = _read_lock(lock)
    except RunFolderError:
        return
    if holder is not None and holder.get("pid") == os.getpid():
        lock.unlink(missing_ok=True)


@contextmanager
def run_lock(out: Path, hold: bool) -> Iterator[None]:
    """Hold `out/run.lock` for the block (on the main process; `hold=False` on the others)."""
    lock = acquire_lock(out) if hold else None
    try:
        yield
    finally:
        if lock is not None:
            release_lock(lock)


# --- the final model ----------------------------------------------------------------------------------------


def save_model_atomically(out: Path, save_fn: Callable[[Path], None]) -> None:
    """Write the final model with `save_fn(tmp)` and swap it into `out` (config.json out first, in last)."""
    tmp = out / MODEL_TMP
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    save_fn(tmp)
    for p in tmp.iterdir():
        if not p.is_file():
            raise RuntimeError(f"model save wrote a folder {p}; expected only files")
        with open(p, "rb+") as fh:  # on disk before the swap makes it the model
            os.fsync(fh.fileno())
    fsync_dir(tmp)
    (out / "config.json").unlink(missing_ok=True)
    fsync_dir(out)
    new = {p.name for p in tmp.iterdir()}
    for old in _model_files(out):
        if old.name not in new:
            old.unlink()
    for name in sorted(new - {"config.json"}):
        os.replace(tmp / name, out / name)
    if (tmp / "config.json").exists():
        os.replace(tmp / "config.json", out / "config.json")
    fsync_dir(out)
    tmp.rmdir()
