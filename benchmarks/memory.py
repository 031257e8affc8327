"""Peak resident memory of the training step at batch 16 and of the agent at ALFRED's longest episode.

Each is measured in a fresh child process (`python -m benchmarks.memory train|agent`), whose peak RSS is
the figure, so the parent's other benchmarks do not count. The peak is the child's own high-water mark
(`VmHWM` of /proc/self/status): Linux carries `ru_maxrss` over fork and exec, so there a child started by a
large parent reports the parent's peak (which made both figures equal before).
"""

from __future__ import annotations

import json
import resource
import subprocess
import sys
from pathlib import Path
from typing import Any

from benchmarks.common import REPO


def peak_rss_mib() -> float:
    """This process's own peak resident memory, MiB (VmHWM; `ru_maxrss` where /proc is absent)."""
    status = Path("/proc/self/status")
    if status.is_file():
        for line in status.read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024  # kB
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _train(lengths: list[int]) -> None:
    from benchmarks.train_step import episode_batch, full_size_model, step_fn

    model = full_size_model()
    step_fn(model, episode_batch(model, lengths))()


def _agent(steps: int) -> None:
    import numpy as np
    from liam_hf.processing.processing_liam import LiamProcessor
    from PIL import Image

    from benchmarks.train_step import full_size_model
    from liam_hf.agent import LiamAgent

    model = full_size_model()
    agent = LiamAgent(model, LiamProcessor.from_config(model.config))
    agent.reset("put a washed apple on the counter")
    rng = np.random.default_rng(0)
    frame = Image.fromarray(rng.integers(0, 256, (300, 300, 3), dtype=np.uint8))
    semantic_map = (rng.random((model.config.map_channels, 60, 60)) > 0.9).astype(np.float32)
    for _ in range(steps):
        agent.act(frame, semantic_map=semantic_map)


def measure(train_lengths: list[int], agent_steps: int) -> dict[str, Any]:
    """Peak RSS (MiB) of each child; the train child also reports its batch."""
    out: dict[str, Any] = {}
    for what, arg in (("train_step", json.dumps(train_lengths)), ("agent", str(agent_steps))):
        proc = subprocess.run(
            [sys.executable, "-m", "benchmarks.memory", what, arg],
            cwd=REPO, capture_output=True, text=True, check=False,
        )  # fmt: skip
        if proc.returncode:
            raise RuntimeError(f"memory child {what} failed:\n{proc.stderr[-3000:]}")
        out[f"{what}_peak_rss_mib"] = json.loads(proc.stdout.strip().splitlines()[-1])["peak_rss_mib"]
    out["train_step_episodes"] = len(train_lengths)
    out["agent_steps"] = agent_steps
    return out


if __name__ == "__main__":
    what, arg = sys.argv[1], sys.argv[2]
    if what == "train_step":
        _train(json.loads(arg))
    elif what == "agent":
        _agent(int(arg))
    else:
        raise SystemExit(
            f"usage: python -m benchmarks.memory train_step LENGTHS_JSON | agent STEPS; got {what!r}"
        )
    print(json.dumps({"peak_rss_mib": round(peak_rss_mib(), 1)}))
