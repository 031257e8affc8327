"""benchmarks/run.py: the JSON keys, the real-length reader, the table."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import alfred_train_lengths, interleaved
from benchmarks.run import MATMUL_CALL_BUDGET_S, headline, markdown, matmul_size

KEYS = [
    "precision",
    "demo.seconds",
    "train_step.flop_efficiency",
    "train_step.cache_speedup",
    "agent.weight_read_ratio",
    "agent.speedup_100",
    "agent.e2e_peak_fraction",
    "feature_extraction.efficiency",
    "data.ratio",
    "memory",
]


def _record() -> dict:
    machine = {"cpu": "Xeon", "logical_cpus": 2, "cpu_flags": ["avx512f"], "torch": "2", "torch_threads": 2,
               "load_average_1min": 1.0}  # fmt: skip
    return {
        "mode": "quick",
        "machine": machine,
        "machine_after": machine,
        "train_step": {"flop_efficiency": 0.31, "cache_speedup": 12.0},
        "agent": {"speedup": {"100": 21.0}, "weight_read_ratio": 1.7, "e2e_peak_fraction": 0.4},
    }


def test_the_json_has_exactly_the_ten_keys_with_none_for_sections_not_run() -> None:
    summary = headline(_record())
    assert list(summary) == KEYS
    assert summary["agent.speedup_100"] == 21.0 and summary["data.ratio"] is None
    json.dumps(summary)


def test_markdown_says_which_goals_are_met() -> None:
    table = markdown(_record())
    assert "| `agent.speedup_100` | >= 20 | 21 | yes |" in table
    assert "| `train_step.flop_efficiency` | >= 0.60 | 0.31 | no |" in table
    assert "CPU Xeon" in table


def test_episode_lengths_count_the_low_actions_plus_stop(tmp_path: Path) -> None:
    for i, n in enumerate([3, 7]):
        trial = tmp_path / "json_2.1.0" / "train" / f"task{i}" / "trial_T1"
        trial.mkdir(parents=True)
        low = [{"api_action": {"action": "MoveAhead"}, "high_idx": 0} for _ in range(n)]
        trial.joinpath("traj_data.json").write_text(
            json.dumps({"plan": {"high_pddl": [], "low_actions": low}})
        )
    assert alfred_train_lengths(tmp_path).tolist() == [4, 8]
    with pytest.raises(FileNotFoundError, match="no ALFRED train annotations"):
        alfred_train_lengths(tmp_path / "missing")


def test_the_precision_matmul_shrinks_where_bf16_is_emulated_slowly() -> None:
    fast = 2 * 2048**3 / MATMUL_CALL_BUDGET_S  # exactly fits the budget at 2048
    assert matmul_size(fast) == 2048
    assert matmul_size(fast / 2) == 1024
    assert matmul_size(0.30e9) == 512  # an AVX2-only EPYC's bf16: a 2048 matmul takes about a minute


def test_interleaved_runs_each_function_every_round_and_reports_medians() -> None:
    calls: list[str] = []
    t = interleaved({"a": lambda: calls.append("a"), "b": lambda: calls.append("b")}, repeats=3, warmup=1)
    assert calls == ["a", "b"] * 4 and set(t) == {"a", "b"}


def test_a_memory_child_reports_its_own_peak_not_its_large_parents(tmp_path: Path) -> None:
    """Linux carries ru_maxrss over fork and exec: a child of a 3 GiB parent read it as its own peak.

    The child itself imports torch (about 0.5 to 0.8 GiB resident), far below the parent's 3 GiB.
    """
    import subprocess

    root = Path(__file__).resolve().parent.parent
    parent = (
        "import subprocess, sys\n"
        "ballast = bytearray(3 << 30)\n"
        "ballast[:: 4096] = b'x' * len(ballast[:: 4096])\n"  # touch every page: 3 GiB resident
        "child = 'from benchmarks.memory import peak_rss_mib; print(peak_rss_mib())'\n"
        "print(subprocess.run([sys.executable, '-c', child], capture_output=True, text=True,"
        " check=True).stdout)\n"
    )
    run = subprocess.run(
        [sys.executable, "-c", parent], cwd=root, capture_output=True, text=True, check=True, timeout=300
    )
    assert float(run.stdout.split()[-1]) < 1536, run.stdout
