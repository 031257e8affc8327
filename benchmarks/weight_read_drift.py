"""Does what runs before the agent section slow its cached step against the weight copy? One process.

The full runs of `benchmarks/run.py` reported `agent.weight_read_ratio` 1.73 and 1.99 where runs of the agent
section alone gave 1.12 to 1.35, and the full run's train_step section before it counts FLOPs with
FlopCounterMode and runs full-size training steps at batch 16 (4 GB of allocations, then freed);
torch.profiler (`python -m benchmarks.train_step --profile`) was a suspect too. This measures the ratio
(`benchmarks.agent`: the cached step after 100 steps over copying the fusion part's weight bytes,
interleaved) in rounds of one process, each after one of those, and twice after nothing, whose spread is
the ratio's own on this host at this time.

    python -m benchmarks.weight_read_drift [--repeats 20] [--json FILE]
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch

from benchmarks.common import (
    alfred_train_lengths,
    benchmark_main,
    cpu_description,
    interleaved,
    sample_lengths,
)

#: Full-size training steps at batch 16 the training round runs (the train_step section runs about 10).
TRAINING_STEPS = 3


def _ratio(cached: Callable[[], Any], copy: Callable[[], Any], repeats: int) -> dict[str, float]:
    """The cached step and the copy, ms, interleaved, and their ratio (`agent.weight_read_ratio`)."""
    t = interleaved({"cached": cached, "copy": copy}, repeats)
    return {
        "cached_step_ms": round(1e3 * t["cached"], 2),
        "weight_copy_ms": round(1e3 * t["copy"], 2),
        "weight_read_ratio": round(t["cached"] / t["copy"], 3),
    }


def _training_steps() -> None:
    """What the train_step section runs: full-size training steps at batch 16 on real ALFRED lengths."""
    from benchmarks.train_step import episode_batch, full_size_model, step_fn

    model = full_size_model()
    step = step_fn(model, episode_batch(model, sample_lengths(alfred_train_lengths(), 16)))
    for _ in range(TRAINING_STEPS):
        step()


def measure(repeats: int) -> dict[str, Any]:
    """The ratio after nothing, torch.profiler, FlopCounterMode, training steps, and nothing again."""
    from benchmarks.agent import fusion_bytes, step_pair
    from benchmarks.train_step import count_flops, full_size_model, self_seconds

    model = full_size_model().eval()
    source = torch.empty(fusion_bytes(model) // 4, dtype=torch.float32).normal_()
    dest = torch.empty_like(source)
    cached, _, _ = step_pair(model, 100)

    def copy() -> None:
        dest.copy_(source)

    before: dict[str, Callable[[], Any]] = {
        "nothing": lambda: None,
        "nothing, again": lambda: None,
        "torch.profiler over one cached step": lambda: self_seconds(lambda: float(cached().sum())),
        "FlopCounterMode over one cached step": lambda: count_flops(cached),
        f"{TRAINING_STEPS} full-size training steps at batch 16": _training_steps,
        "nothing, last": lambda: None,
    }
    rounds = {}
    for name, fn in before.items():
        fn()
        rounds[name] = _ratio(cached, copy, repeats)
    ratios = [r["weight_read_ratio"] for r in rounds.values()]
    return {
        "rounds": rounds,
        "ratio_range": [min(ratios), max(ratios)],
        "fusion_weight_bytes": source.numel() * 4,
        "cpu": cpu_description(),
    }


def main(argv: list[str] | None = None) -> int:
    return benchmark_main(__doc__, measure, argv, repeats=20)


if __name__ == "__main__":
    raise SystemExit(main())
