"""Closed-loop rollout speed.

A trained LIAM on N trials of a synthetic split, all environments stepped at once and the model batched over
their episodes on its key/value cache (`liam rollout`'s loop).

Reports the wall time of the whole rollout (goal: 40 valid_unseen trials of the demo model within 2 minutes
on the 2-vCPU development machine), split into the environment's time (world update and rendering of the
300x300 frame) and the policy's (preprocessing and the model's step), the number of steps and the success
rate, with the CPU named. `--compare_unbatched` also runs the same trials one episode at a time (the ratio
is measured in the same run).

Usage: python benchmarks/rollout_bench.py --model_path demo_out/train --data_source demo_out/data
       [--split valid_unseen] [--num_trials 40] [--num_envs 40] [--compare_unbatched] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path
from typing import Any

import torch


def _cpu() -> str:
    for line in Path("/proc/cpuinfo").read_text().splitlines() if Path("/proc/cpuinfo").exists() else []:
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return platform.processor() or platform.machine()


class _Timed:
    """Wraps an object's method calls to add their seconds to `total[key]`."""

    def __init__(self, inner: Any, total: dict[str, float], key: str, methods: tuple[str, ...]) -> None:
        self._inner, self._total, self._key, self._methods = inner, total, key, methods

    def __getattr__(self, name: str) -> Any:
        attr = getattr(self._inner, name)
        if name not in self._methods:
            return attr

        def timed(*args: Any, **kwargs: Any) -> Any:
            start = time.perf_counter()
            try:
                return attr(*args, **kwargs)
            finally:
                self._total[self._key] += time.perf_counter() - start

        return timed


def _run(model: Any, processor: Any, trials: list, num_envs: int, classes: list[str]) -> dict[str, Any]:
    from liam_hf.agent import LiamAgent
    from liam_hf.evaluation.policies import LiamPolicy
    from liam_hf.evaluation.rollout import run_policy, success_metrics
    from liam_hf.synthetic.env import SyntheticAlfredEnv

    total = {"env_s": 0.0, "policy_s": 0.0}
    policy = _Timed(LiamPolicy(LiamAgent(model, processor)), total, "policy_s", ("start", "act", "keep"))
    policy.name = "liam"

    def make_env() -> Any:
        return _Timed(SyntheticAlfredEnv(map_object_classes=classes), total, "env_s", ("reset", "step"))

    start = time.perf_counter()
    records = run_policy(policy, trials, make_env, num_envs=num_envs, progress_bar=False)
    wall = time.perf_counter() - start
    steps = sum(len(r.actions) for r in records)
    m = success_metrics(records)
    return {
        "num_envs": num_envs,
        "wall_s": round(wall, 2),
        "env_s": round(total["env_s"], 2),
        "policy_s": round(total["policy_s"], 2),
        "steps": steps,
        "ms_per_step": round(1000 * wall / max(steps, 1), 2),
        "success_rate": m["success_rate"],
        "goal_condition_rate": m["goal_condition_rate"],
        "ends": m["ends"],
    }


def rollout_benchmark(
    model_path: str,
    data_source: str,
    split: str = "valid_unseen",
    num_trials: int = 40,
    num_envs: int = 40,
    compare_unbatched: bool = False,
) -> dict[str, Any]:
    """Time the batched rollout of a saved model on `num_trials` trials of `split`.

    Optionally also one episode at a time; returns the measurements with the CPU and torch's thread count.
    """
    from liam_hf.evaluation.rollout import load_trials
    from liam_hf.loading import load_model

    _, model, processor, train_cfg = load_model(model_path)
    classes = list(train_cfg.get("map_object_classes", []))
    trials = load_trials(data_source, split, num_trials)
    out: dict[str, Any] = {
        "benchmark": "rollout",
        "model_path": model_path,
        "split": split,
        "num_trials": len(trials),
        "cpu": _cpu(),
        "logical_cpus": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "load_average_1min": round(os.getloadavg()[0], 2),
        "batched": _run(model, processor, trials, num_envs, classes),
    }
    if compare_unbatched:
        out["one_at_a_time"] = _run(model, processor, trials, 1, classes)
        out["batched_speedup"] = round(out["one_at_a_time"]["wall_s"] / out["batched"]["wall_s"], 2)
    out["goal_s"] = 120
    out["within_goal"] = out["batched"]["wall_s"] <= out["goal_s"]
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model_path", required=True, help="saved LiamForActionPrediction (demo_out/train)")
    parser.add_argument("--data_source", required=True, help="synthetic ALFRED folder (demo_out/data)")
    parser.add_argument("--split", default="valid_unseen")
    parser.add_argument("--num_trials", type=int, default=40)
    parser.add_argument("--num_envs", type=int, default=40)
    parser.add_argument("--compare_unbatched", action="store_true")
    parser.add_argument("--json", default=None, help="also write the result to this file")
    args = parser.parse_args()
    result = rollout_benchmark(
        args.model_path, args.data_source, args.split, args.num_trials, args.num_envs, args.compare_unbatched
    )
    text = json.dumps(result, indent=1)
    print(text)
    if args.json:
        Path(args.json).write_text(text + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
