"""Several processes give the same weights as one process with the same global batch (docs/design.md 5.1)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file
from training_utils import REPO, TINY_MODEL, read_log, synthetic_root, tiny_train_config

from liam_hf.training.trainer import train


@pytest.fixture(scope="session")
def synth(tmp_path_factory):
    return synthetic_root(tmp_path_factory)


def _max_diff(a_dir, b_dir) -> tuple[float, float]:
    a, b = load_file(str(a_dir / "model.safetensors")), load_file(str(b_dir / "model.safetensors"))
    assert set(a) == set(b)
    return max((a[k] - b[k]).abs().max().item() for k in a), max(a[k].abs().max().item() for k in a)


def _init_weights(cfg):
    from liam_hf.training.trainer import build_model

    torch.manual_seed(cfg.seed)
    model, _ = build_model(cfg)
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


#: fp32: bf16 autocast results depend on the thread count's reduction order (a 2-thread process and two
#: 1-thread ranks differ by ~1e-4 after 3 Adam steps), fp32 ones agree to ~1e-7.
COMMON = {"max_steps": 3, "learning_rate": 3e-3, "mixed_precision": "no", "model": {"use_map": False}}


def _write_tiny_config(synth: Path, path: Path) -> Path:
    """The tiny model's training config (no map, 8 frames, no logging) as a JSON file at `path`."""
    settings = {"data_source": str(synth), "model": {**TINY_MODEL, "use_map": False}, "max_frames": 8,
                "log_with": "none", "progress_bar": False, "save_steps": 0, "logging_steps": 1}  # fmt: skip
    path.write_text(json.dumps(settings))
    return path


def _train_module_args(cfg_file: Path, output_dir: Path) -> list[str]:
    """`-m liam_hf.train ...`: COMMON's end-to-end steps at micro-batch 2, as each launcher runs them."""
    return ["-m", "liam_hf.train", "--config", str(cfg_file), "--stage", "train", "--batch_size", "2",
            "--max_steps", str(COMMON["max_steps"]), "--learning_rate", str(COMMON["learning_rate"]),
            "--mixed_precision", COMMON["mixed_precision"], "--output_dir", str(output_dir)]  # fmt: skip


def test_torchrun_two_processes_equal_one(synth, tmp_path):
    """`torchrun` (and accelerate launch) with 2 processes (CPU, gloo) equal one process.

    Micro-batch 2 on 2 processes == micro-batch 2 x 2 accumulation steps on one: same global batches, same
    dropout, same weights (within float tolerance).
    """
    if shutil.which("torchrun") is None and not os.path.exists(
        os.path.join(os.path.dirname(sys.executable), "torchrun")
    ):
        pytest.skip("torchrun not installed")
    torchrun = os.path.join(os.path.dirname(sys.executable), "torchrun")
    cfg_file = _write_tiny_config(synth, tmp_path / "tiny.json")
    two = tmp_path / "two"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1"}
    cmd = [torchrun, "--standalone", "--nproc_per_node", "2", *_train_module_args(cfg_file, two)]
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=300, check=False)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    one = train(
        tiny_train_config(synth, tmp_path / "one", batch_size=2, gradient_accumulation_steps=2, **COMMON)
    )
    diff, _ = _max_diff(one, two)
    init = _init_weights(tiny_train_config(synth, tmp_path / "x", **COMMON))
    trained = load_file(str(one / "model.safetensors"))
    moved = max((trained[k] - init[k]).abs().max().item() for k in trained)
    assert diff < 1e-5 and moved > 100 * diff, (diff, moved)
    assert [r["loss"] for r in read_log(one)] == pytest.approx([r["loss"] for r in read_log(two)], abs=1e-4)

    # `accelerate launch -m liam_hf.train` runs the same entry point: 2 gloo ranks (accelerate 1.16 starts
    # them with --multi_gpu on a GPU-less machine; --cpu --num_processes 2 would start one) give the same
    accelerate = os.path.join(os.path.dirname(sys.executable), "accelerate")
    if os.path.exists(accelerate):
        acc = tmp_path / "acc"
        cmd_acc = [
            accelerate,
            "launch",
            "--multi_gpu",
            "--num_processes",
            "2",
            "--num_machines",
            "1",
            "--mixed_precision",
            "no",
            "--dynamo_backend",
            "no",
            *_train_module_args(cfg_file, acc),
        ]
        proc = subprocess.run(
            cmd_acc, cwd=REPO, env=env, capture_output=True, text=True, timeout=300, check=False
        )
        assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
        diff_acc, _ = _max_diff(one, acc)
        assert diff_acc < 1e-5, diff_acc


def test_global_batch_normalisation(synth, tmp_path):
    """Losses are normalised over the global batch.

    1 x 4 episodes == 2 x 2 with accumulation (no dropout), though the episodes differ in length.
    """
    model = {"use_map": False, "dropout": 0.0, "attention_dropout": 0.0, "adapter_dropout": 0.0}
    a = train(tiny_train_config(synth, tmp_path / "a", batch_size=4, **{**COMMON, "model": model}))
    b = train(
        tiny_train_config(
            synth, tmp_path / "b", batch_size=2, gradient_accumulation_steps=2, **{**COMMON, "model": model}
        )
    )
    diff, _ = _max_diff(a, b)
    assert diff < 1e-5, diff


def test_streaming_is_split_by_node(synth, tmp_path):
    """A streamed split is divided between processes (every row to exactly one), and trains."""
    from datasets.distributed import split_dataset_by_node

    from liam_hf.data.rows import load_rows

    rows = load_rows(str(synth), "train", streaming=True)
    everything = [(r["trial"], r["annotation_index"]) for r in rows]
    halves = [
        [(r["trial"], r["annotation_index"]) for r in split_dataset_by_node(rows, rank=k, world_size=2)]
        for k in range(2)
    ]
    assert not set(halves[0]) & set(halves[1])
    assert sorted(halves[0] + halves[1]) == sorted(everything)
    out = train(
        tiny_train_config(
            synth, tmp_path / "s", streaming=True, batch_size=2, max_steps=2, model={"use_map": False}
        )
    )
    assert len(read_log(out)) == 2 and (out / "model.safetensors").exists()
