"""Atomic, pickle-free checkpoints: the training state as safetensors and JSON, one rename to appear.

A checkpoint folder `checkpoint-<step>` only ever appears complete: everything is written to
`.tmp-checkpoint-<step>` first and renamed at the end, so an interrupted run leaves at worst a `.tmp-*`
folder that is ignored and cleaned up on the next save.

Nothing is unpickled on `--resume` (a checkpoint is data from disk, perhaps from someone else): the model
and the optimizer's tensors are safetensors, the optimizer's hyper-parameters, the LR scheduler, the
gradient scaler and each process's RNG states are JSON, the data order is a pure function of (seed, step)
recorded in `trainer_state.json`. A folder holding any file other than exactly the ones listed by
`checkpoint_files` is refused, naming the file, and every value read back is checked against the live
object it is loaded into (keys, types, shapes) before it is applied.
"""

from __future__ import annotations

import json
import os
import random
import re
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from liam_hf.loading import CheckpointError

CHECKPOINT_RE = re.compile(r"^checkpoint-(\d+)$")
STATE_FILE = "trainer_state.json"
CONFIG_FILE = "run_config.json"
MODEL_FILE = "model.safetensors"
OPTIMIZER_FILE = "optimizer.safetensors"
SCHEDULER_FILE = "scheduler.json"
SCALER_FILE = "scaler.json"
#: the keys `trainer_state.json` must hold
STATE_KEYS = {"step", "total_steps", "world_size", "global_batch", "scaler", "plan"}
#: more processes than this in a checkpoint is taken as a tampered file, not a real run
MAX_WORLD_SIZE = 65536


def rng_file(rank: int) -> str:
    """The RNG-state file of process `rank`."""
    return f"rng_state_{rank}.json"


def checkpoint_files(world_size: int, scaler: bool) -> set[str]:
    """Exactly the files a checkpoint of a `world_size`-process run holds (`scaler`: fp16 loss scaling)."""
    names = {STATE_FILE, CONFIG_FILE, MODEL_FILE, OPTIMIZER_FILE, SCHEDULER_FILE}
    names.update(rng_file(r) for r in range(world_size))
    if scaler:
        names.add(SCALER_FILE)
    return names


def list_checkpoints(run_dir: str | Path) -> list[Path]:
    """Complete checkpoints in `run_dir`, oldest first (a folder counts once it has its state file)."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        return []
    found = []
    for p in run_dir.iterdir():
        m = CHECKPOINT_RE.match(p.name)
        if m and p.is_dir() and (p / STATE_FILE).is_file():
            found.append((int(m.group(1)), p))
    return [p for _, p in sorted(found)]


def latest_checkpoint(run_dir: str | Path) -> Path | None:
    """The newest complete checkpoint, or None."""
    ckpts = list_checkpoints(run_dir)
    return ckpts[-1] if ckpts else None


def write_checkpoint(
    run_dir: str | Path,
    step: int,
    save_fn: Callable[[Path], None],
    state: dict[str, Any],
    config: dict[str, Any],
    *,
    is_main: bool = True,
    barrier: Callable[[], None] = lambda: None,
    keep: int | None = None,
) -> Path:
    """Write checkpoint `step` atomically.

    `save_fn(tmp_dir)` is called on every process (`save_training_state`: the main process writes the model
    and optimizer, each process its RNG file); the main process then adds the state and config files and
    renames the folder.
    """
    run_dir = Path(run_dir)
    final = run_dir / f"checkpoint-{step}"
    tmp = run_dir / f".tmp-checkpoint-{step}"
    if is_main:
        run_dir.mkdir(parents=True, exist_ok=True)
        for stale in run_dir.glob(".tmp-checkpoint-*"):
            shutil.rmtree(stale, ignore_errors=True)
        tmp.mkdir()
    barrier()
    save_fn(tmp)
    barrier()
    if is_main:
        _write_json(tmp / CONFIG_FILE, config)
        _write_json(tmp / STATE_FILE, state)
        fsync_dir(tmp)
        if final.exists():  # a checkpoint of the same step from an earlier attempt: replace it
            shutil.rmtree(final)
        os.replace(tmp, final)
        fsync_dir(run_dir)
        if keep is not None:
            for old in list_checkpoints(run_dir)[:-keep]:
                shutil.rmtree(old, ignore_errors=True)
    barrier()
    return final


def _write_json(path: Path, value: Any) -> None:
    with open(path, "w", encoding="utf-8") as fh:
        fh.write(json.dumps(value, indent=2, sort_keys=True) + "\n")
        fh.flush()
        os.fsync(fh.fileno())


def fsync_dir(path: Path) -> None:
    """Flush a folder's entries (renames) to disk where the platform allows it."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


# --- reading -----------------------------------------------------------------------------------------


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"{path}: unreadable checkpoint file ({exc})") from exc


def _check_state(state: Any, path: Path) -> None:
    where = path / STATE_FILE
    if not isinstance(state, dict) or set(state) != STATE_KEYS:
        keys = sorted(state) if isinstance(state, dict) else type(state).__name__
        raise CheckpointError(f"{where}: expected the keys {sorted(STATE_KEYS)}, got {keys}")
    for key in ("step", "total_steps", "world_size", "global_batch"):
        if not isinstance(state[key], int) or isinstance(state[key], bool) or state[key] < 0:
            raise CheckpointError(f"{where}: {key} must be an integer >= 0, got {state[key]!r}")
    if not 1 <= state["world_size"] <= MAX_WORLD_SIZE:
        raise CheckpointError(
            f"{where}: world_size must be in [1, {MAX_WORLD_SIZE}], got {state['world_size']}"
        )
    if state["step"] > state["total_steps"]:
        raise CheckpointError(f"{where}: step {state['step']} is past total_steps {state['total_steps']}")
    if not isinstance(state["scaler"], bool):
        raise CheckpointError(f"{where}: scaler must be true or false, got {state['scaler']!r}")


def read_checkpoint(path: str | Path) -> tuple[dict[str, Any], dict[str, Any]]:
    """(trainer state, run config) of a complete checkpoint; a clear error for anything else.

    The folder must hold exactly `checkpoint_files(...)`: a missing file or one this package does not write
    (a `.pkl` of another trainer, a stray copy) is refused, naming it.
    """
    path = Path(path)
    if not path.is_dir():
        raise CheckpointError(f"checkpoint folder not found: {path}")
    if not (path / STATE_FILE).is_file() or not (path / CONFIG_FILE).is_file():
        raise CheckpointError(
            f"{path} is not a complete liam checkpoint (no {STATE_FILE} / {CONFIG_FILE}); was it written by "
            "`liam train` / `liam pretrain`?"
        )
    state = _read_json(path / STATE_FILE)
    _check_state(state, path)
    expected = checkpoint_files(state["world_size"], state["scaler"])
    present = {p.name for p in path.iterdir()}
    for name in sorted(present - expected):
        raise CheckpointError(
            f"{path / name}: not a file liam checkpoints hold (expected exactly {sorted(expected)}); "
            "refusing the checkpoint rather than guessing what the file is"
        )
    for name in sorted(expected - present):
        raise CheckpointError(f"{path}: incomplete checkpoint, {name} is missing")
    for name in sorted(expected):
        if not (path / name).is_file():
            raise CheckpointError(f"{path / name}: expected a regular file")
    config = _read_json(path / CONFIG_FILE)
    if not isinstance(config, dict):
        raise CheckpointError(f"{path / CONFIG_FILE}: expected a mapping of run settings")
    return state, config


def check_resumable(saved: dict[str, Any], current: dict[str, Any], where: str) -> None:
    """Refuse a checkpoint written by a run of another stage or another model architecture."""
    keys = (
        "stage",
        "model",
        "init_from",
        "map_object_classes",
        "seed",
        "batch_size",
        "gradient_accumulation_steps",
        "learning_rate",
        "min_learning_rate",
        "warmup_steps",
        "max_steps",
        "num_epochs",
        "train_split",
        "annotations",
        "max_episodes",
        "max_frames",
        "weight_decay",
    )
    diffs = [
        f"{k}: checkpoint {saved.get(k)!r} vs now {current.get(k)!r}"
        for k in keys
        if saved.get(k) != current.get(k)
    ]
    if diffs:
        raise CheckpointError(
            f"checkpoint {where} comes from another model or run; resuming would not continue "
            "it exactly. Differences: " + "; ".join(diffs)
        )


# --- the training state --------------------------------------------------------------------------------


@dataclass
class TrainingState:
    """The live objects a checkpoint restores: the unwrapped model, optimizer, LR scheduler, grad scaler."""

    model: torch.nn.Module
    optimizer: Any
    scheduler: Any
    scaler: Any = None


def save_training_state(folder: Path, objs: TrainingState, rank: int, is_main: bool) -> None:
    """Write the training state into `folder` (called on every process: each writes its RNG file)."""
    from safetensors.torch import save_file

    if is_main:
        save_file(_unique_tensors(objs.model), str(folder / MODEL_FILE), metadata={"format": "pt"})
        tensors, groups = _optimizer_payload(objs.optimizer.state_dict())
        save_file(tensors, str(folder / OPTIMIZER_FILE), metadata={"param_groups": json.dumps(groups)})
        _write_json(folder / SCHEDULER_FILE, objs.scheduler.state_dict())
        if objs.scaler is not None:
            _write_json(folder / SCALER_FILE, objs.scaler.state_dict())
    _write_json(folder / rng_file(rank), _rng_state())


def load_training_state(folder: Path, state: dict[str, Any], objs: TrainingState, rank: int) -> None:
    """Restore `objs` (and this process's RNGs) from a checkpoint checked by `read_checkpoint`."""
    from safetensors import SafetensorError
    from safetensors.torch import load_model

    if state["scaler"] != (objs.scaler is not None):
        raise CheckpointError(
            f"{folder}: the checkpoint {'has' if state['scaler'] else 'has no'} fp16 gradient scaler, this "
            f"run {'has none' if state['scaler'] else 'has one'}; resume with the same mixed_precision"
        )
    if rank >= state["world_size"]:
        raise CheckpointError(
            f"{folder}: written by {state['world_size']} process(es), this is process {rank}; resume with "
            "the same number of processes"
        )
    try:
        load_model(objs.model, str(folder / MODEL_FILE), strict=True)
    except (RuntimeError, SafetensorError, OSError) as exc:
        raise CheckpointError(f"{folder / MODEL_FILE}: does not fit this model: {exc}") from exc
    _load_optimizer(folder / OPTIMIZER_FILE, objs.optimizer)
    _load_like(folder / SCHEDULER_FILE, objs.scheduler)
    if objs.scaler is not None:
        _load_like(folder / SCALER_FILE, objs.scaler)
    _set_rng_state(_read_json(folder / rng_file(rank)), folder / rng_file(rank))


def _unique_tensors(model: torch.nn.Module) -> dict[str, torch.Tensor]:
    """The state dict with each tied tensor once, under its first name (as `save_pretrained` keeps it)."""
    out, seen = {}, set()
    for name, tensor in model.state_dict().items():
        key = (tensor.untyped_storage().data_ptr(), tensor.storage_offset(), tuple(tensor.shape))
        if tensor.numel() and key in seen:
            continue
        seen.add(key)
        out[name] = tensor.detach().to("cpu").contiguous()
    return out


def _optimizer_payload(sd: dict[str, Any]) -> tuple[dict[str, torch.Tensor], list[dict[str, Any]]]:
    """(tensors keyed `state.<param index>.<name>`, JSON-able param groups) of an optimizer state dict."""
    tensors = {}
    for index, per_param in sd["state"].items():
        for name, value in per_param.items():
            if not isinstance(value, torch.Tensor):
                raise TypeError(f"optimizer state {name!r} of parameter {index} is not a tensor: {value!r}")
            tensors[f"state.{index}.{name}"] = value.detach().to("cpu").contiguous()
    return tensors, sd["param_groups"]


def _load_optimizer(path: Path, optimizer: Any) -> None:
    """Check the saved groups and per-parameter tensors against `optimizer`, then load them."""
    from safetensors import SafetensorError, safe_open
    from safetensors.torch import load_file

    try:
        with safe_open(str(path), "pt") as fh:
            meta = fh.metadata() or {}
        tensors = load_file(str(path))
        groups = json.loads(meta["param_groups"])
    except (SafetensorError, OSError, KeyError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"{path}: unreadable optimizer state ({exc!r})") from exc
    current = optimizer.state_dict()["param_groups"]
    if not isinstance(groups, list) or len(groups) != len(current):
        raise CheckpointError(f"{path}: expected {len(current)} parameter groups")
    params = {}
    for saved, now, live in zip(groups, current, optimizer.param_groups, strict=True):
        if not isinstance(saved, dict) or set(saved) != set(now) or saved["params"] != now["params"]:
            raise CheckpointError(f"{path}: parameter groups do not match this model's optimizer")
        _check_types(saved, json.loads(json.dumps(now)), path)
        params.update(zip(now["params"], live["params"], strict=True))
        for key in ("betas",):
            if key in saved:
                saved[key] = tuple(saved[key])
    state: dict[int, dict[str, torch.Tensor]] = {}
    for key, value in tensors.items():
        head, index, name = (key.split(".", 2) + ["", ""])[:3]
        if head != "state" or not index.isdigit() or int(index) not in params:
            raise CheckpointError(f"{path}: unexpected tensor {key!r}")
        if name != "step" and value.shape != params[int(index)].shape:
            raise CheckpointError(
                f"{path}: {key} has shape {tuple(value.shape)}, the parameter "
                f"{tuple(params[int(index)].shape)}"
            )
        state.setdefault(int(index), {})[name] = value
    try:
        optimizer.load_state_dict({"state": state, "param_groups": groups})
    except (ValueError, KeyError, RuntimeError, TypeError) as exc:
        raise CheckpointError(f"{path}: does not fit this optimizer: {exc}") from exc


def _check_types(saved: dict[str, Any], expected: dict[str, Any], path: Path) -> None:
    """Same keys, and each value of the JSON type the live object's own state has."""
    if set(saved) != set(expected):
        raise CheckpointError(f"{path}: expected the keys {sorted(expected)}, got {sorted(saved)}")
    for key, value in expected.items():
        ok = type(saved[key]) is type(value) or (
            isinstance(value, float) and type(saved[key]) is int  # JSON writes 1.0 as 1.0, some writers as 1
        )
        if not ok:
            raise CheckpointError(f"{path}: {key} must be {type(value).__name__}, got {saved[key]!r}")


def _load_like(path: Path, obj: Any) -> None:
    """Load a JSON state into `obj` (a scheduler or scaler) after checking it has `obj`'s keys and types."""
    saved = _read_json(path)
    if not isinstance(saved, dict):
        raise CheckpointError(f"{path}: expected a mapping")
    _check_types(saved, json.loads(json.dumps(obj.state_dict())), path)
    try:
        obj.load_state_dict(saved)
    except (ValueError, KeyError, RuntimeError, TypeError) as exc:
        raise CheckpointError(f"{path}: {exc}") from exc


def _rng_state() -> dict[str, Any]:
    version, internal, gauss = random.getstate()
    _, keys, pos, has_gauss, cached = np.random.get_state()
    cuda = [s.tolist() for s in torch.cuda.get_rng_state_all()] if torch.cuda.is_available() else []
    return {
        "python": [version, list(internal), gauss],
        "numpy": {"key": keys.tolist(), "pos": pos, "has_gauss": has_gauss, "cached_gaussian": cached},
        "torch": torch.get_rng_state().tolist(),
        "cuda": cuda,
    }


def _set_rng_state(saved: Any, path: Path) -> None:
    """Restore Python's, numpy's and torch's generators; any malformed value is an error naming the file."""
    try:
        if set(saved) != {"python", "numpy", "torch", "cuda"}:
            raise ValueError(f"expected the keys cuda, numpy, python, torch, got {sorted(saved)}")
        version, internal, gauss = saved["python"]
        if not all(isinstance(v, int) for v in internal):
            raise ValueError("python state must be integers")
        random.setstate((version, tuple(internal), gauss))
        np_state = saved["numpy"]
        keys = np.asarray(np_state["key"], dtype=np.uint64)
        if keys.shape != (624,) or int(keys.max(initial=0)) >= 2**32:
            raise ValueError("numpy key must be 624 unsigned 32-bit integers")
        np.random.set_state(
            (
                "MT19937",
                keys.astype(np.uint32),
                np_state["pos"],
                np_state["has_gauss"],
                np_state["cached_gaussian"],
            )
        )
        torch.set_rng_state(_byte_tensor(saved["torch"]))
        if torch.cuda.is_available() and len(saved["cuda"]) == torch.cuda.device_count():
            torch.cuda.set_rng_state_all([_byte_tensor(s) for s in saved["cuda"]])
    except (ValueError, TypeError, KeyError, RuntimeError, OverflowError) as exc:
        raise CheckpointError(f"{path}: malformed RNG state ({exc})") from exc


def _byte_tensor(values: Any) -> torch.Tensor:
    if not isinstance(values, list) or not all(isinstance(v, int) and 0 <= v < 256 for v in values):
        raise ValueError("a torch RNG state must be a list of bytes")
    return torch.tensor(values, dtype=torch.uint8)
