"""LIAM speed benchmarks on this machine: each figure a ratio of two things measured side by side in one run.

    python benchmarks/run.py [--quick] [--json FILE] [--details FILE] [--only SECTION ...]

Sections: precision, train_step, agent, feature_extraction, data, memory, cli_help, synthetic, demo (full
run only).
--quick (about 5 minutes on 2 vCPUs) uses smaller batches and fewer repeats; the rows say so.
--json writes the ten headline figures; --details every measured number. benchmarks/BENCHMARKS.md explains
each figure and its goal.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks import agent, cli_help, data, features, memory, train_step
from benchmarks.common import (
    REPO,
    alfred_train_lengths,
    cpu_description,
    interleaved,
    matmul_fn,
    sample_lengths,
    timed,
)

SECTIONS = (
    "precision", "train_step", "agent", "feature_extraction", "data", "memory", "cli_help", "synthetic",
    "demo",
)  # fmt: skip
FULL = {"episodes": 16, "raw_episodes": 4, "repeats": 3, "agent_repeats": 10, "feature_trials": 8,
        "data_episodes": 256, "help_repeats": 3, "synthetic_trials": 24, "agent_steps": 100}  # fmt: skip
QUICK = {"episodes": 4, "raw_episodes": 1, "repeats": 2, "agent_repeats": 5, "feature_trials": 2,
         "data_episodes": 64, "help_repeats": 1, "synthetic_trials": 8, "agent_steps": 20}  # fmt: skip
AGENT_LENGTHS = (25, 50, 100, 200)
LONGEST_ALFRED_EPISODE = 235
#: Matrix sizes of the precision section, largest first, and the longest one bf16 matmul of it may take:
#: where bf16 is emulated with AVX2 only (an AMD EPYC without AVX-512: 0.30 GFLOP/s), a 2048 x 2048 bf16
#: matmul takes about a minute, and the section measures a smaller matrix.
MATMUL_SIZES = (2048, 1024, 512)
MATMUL_CALL_BUDGET_S = 2.0


def matmul_size(bf16_flops_per_s: float) -> int:
    """The largest of MATMUL_SIZES whose bf16 matmul fits MATMUL_CALL_BUDGET_S at the given rate."""
    for n in MATMUL_SIZES:
        if 2.0 * n**3 / bf16_flops_per_s <= MATMUL_CALL_BUDGET_S:
            return n
    return MATMUL_SIZES[-1]


def precision_section(repeats: int) -> dict[str, Any]:
    """What `mixed_precision: auto` picks here, and the fp32 / bf16 matmul throughput behind it."""
    import torch

    from liam_hf.precision import decide_precision

    choice, why = decide_precision("auto", "cuda" if torch.cuda.is_available() else "cpu")
    probe, probe_flops = matmul_fn(MATMUL_SIZES[-1], dtype=torch.bfloat16)
    probe()
    n = matmul_size(probe_flops / timed(probe))
    fp32, flops = matmul_fn(n, dtype=torch.float32)
    bf16, _ = matmul_fn(n, dtype=torch.bfloat16)
    t = interleaved({"fp32": fp32, "bf16": bf16}, repeats)
    return {
        "auto": "fp32" if choice == "no" else choice,
        "reason": why,
        "fp32_matmul_gflops": flops / t["fp32"] / 1e9,
        "bf16_matmul_gflops": flops / t["bf16"] / 1e9,
        "bf16_over_fp32": t["fp32"] / t["bf16"],
        "matmul": f"{n} x {n}",
    }


def synthetic_workers(trials: int) -> dict[str, Any]:
    """The synthetic generator with one worker process per core vs one process, same trials, same bytes."""
    import os

    from liam_hf.synthetic import generate_synthetic_alfred, tree_digest

    work = Path(tempfile.mkdtemp(prefix="liam-bench-synthetic-"))
    digests: dict[int, str] = {}
    workers = os.cpu_count() or 1

    def make(n: int) -> None:
        kw = {"num_train": trials, "num_valid": 2, "seed": 0, "num_floor_plans": 4, "overwrite": True}
        digests[n] = tree_digest(generate_synthetic_alfred(work / str(n), workers=n, **kw))

    t = interleaved({"one": lambda: make(1), "all": lambda: make(workers)}, 1, warmup=0)
    return {"workers": workers, "one_process_s": t["one"], "all_cores_s": t["all"],
            "speedup": t["one"] / t["all"], "same_bytes": digests[1] == digests[workers]}  # fmt: skip


def demo_section() -> dict[str, Any]:
    """`liam demo` wall time in a fresh process, from a fresh folder."""
    out = Path(tempfile.mkdtemp(prefix="liam-bench-demo-")) / "demo"
    start = time.perf_counter()
    liam = str(Path(sys.executable).with_name("liam"))
    subprocess.run([liam, "demo", "--out", str(out), "--no-progress_bar"], cwd=REPO, check=True,
                   stdout=subprocess.DEVNULL)  # fmt: skip
    seconds = time.perf_counter() - start
    summary = json.loads((out / "results" / "demo_summary.json").read_text())
    return {
        "seconds": seconds,
        "output_dir": str(out),  # kept: the run's tables feed README's demo section (scripts/demo_readme.py)
        "stages_s": summary["timings_s"],
        "margin_over_best_baseline_points": summary["margin_over_best_baseline_points"],
        "goal_s": 300,
    }


def run(sections: list[str], quick: bool) -> dict[str, Any]:
    """Every requested section's record (plus the machine's description before and after)."""
    s = QUICK if quick else FULL
    record: dict[str, Any] = {"mode": "quick" if quick else "full", "machine": cpu_description()}
    real_lengths = alfred_train_lengths()
    lengths = sample_lengths(real_lengths, s["episodes"])
    steps = {
        "precision": lambda: precision_section(5),
        "train_step": lambda: train_step.measure(
            lengths, s["repeats"], lengths[: s["raw_episodes"]], 2, cpu_recipe=not quick
        ),
        "agent": lambda: agent.measure(AGENT_LENGTHS, s["agent_repeats"], s["agent_steps"]),
        "feature_extraction": lambda: features.measure(s["feature_trials"], s["repeats"]),
        "data": lambda: data.measure(s["data_episodes"], len(lengths) / record["train_step"]["step_seconds"]),
        "memory": lambda: memory.measure(sample_lengths(real_lengths, 16), LONGEST_ALFRED_EPISODE),
        "cli_help": lambda: cli_help.measure(s["help_repeats"]),
        "synthetic": lambda: synthetic_workers(s["synthetic_trials"]),
        "demo": demo_section,
    }
    if "data" in sections and "train_step" not in sections:
        sections = ["train_step", *sections]
    for name in SECTIONS:
        if name in sections and not (name == "demo" and quick):
            start = time.perf_counter()
            print(f"[bench] {name} ...", file=sys.stderr, flush=True)
            record[name] = steps[name]()
            record[name]["section_seconds"] = time.perf_counter() - start
    record["machine_after"] = cpu_description()
    return record


def headline(record: dict[str, Any]) -> dict[str, Any]:
    """The ten figures of the --json file (None where a section did not run)."""

    def get(section: str, key: str) -> Any:
        return record.get(section, {}).get(key)

    return {
        "precision": record.get("precision"),
        "demo.seconds": get("demo", "seconds"),
        "train_step.flop_efficiency": get("train_step", "flop_efficiency"),
        "train_step.cache_speedup": get("train_step", "cache_speedup"),
        "agent.weight_read_ratio": get("agent", "weight_read_ratio"),
        "agent.speedup_100": (get("agent", "speedup") or {}).get("100"),
        "agent.e2e_peak_fraction": get("agent", "e2e_peak_fraction"),
        "feature_extraction.efficiency": get("feature_extraction", "efficiency"),
        "data.ratio": get("data", "ratio"),
        "memory": record.get("memory"),
    }


#: (headline key, goal text, is the goal met) for the Markdown table.
GOALS: dict[str, tuple[str, Any]] = {
    "demo.seconds": ("<= 300 s", lambda v: v <= 300),
    "train_step.flop_efficiency": (">= 0.60", lambda v: v >= 0.60),
    "train_step.cache_speedup": ("context (no goal)", None),
    "agent.weight_read_ratio": ("<= 1.5", lambda v: v <= 1.5),
    "agent.speedup_100": (">= 20", lambda v: v >= 20),
    "agent.e2e_peak_fraction": (">= 0.5", lambda v: v >= 0.5),
    "feature_extraction.efficiency": (">= 0.95", lambda v: v >= 0.95),
    "data.ratio": (">= 10", lambda v: v >= 10),
}


def markdown(record: dict[str, Any]) -> str:
    """The headline figures as a Markdown table (figure, goal, measured, met), with the machine."""
    m = record["machine"]
    lines = [
        f"{record['mode']} run; CPU {m['cpu']} ({m['logical_cpus']} logical CPUs; flags "
        f"{' '.join(m['cpu_flags'])});",
        (
            f"torch {m['torch']}, {m['torch_threads']} threads; 1-minute load average "
            f"{m['load_average_1min']} before, {record['machine_after']['load_average_1min']} after."
        ),
        "",
        "| figure | goal | measured | met |",
        "|---|---|---:|---|",
    ]
    for key, value in headline(record).items():
        if key in GOALS and value is not None:
            goal, test = GOALS[key]
            met = "-" if test is None else ("yes" if test(value) else "no")
            lines.append(f"| `{key}` | {goal} | {value:.3g} | {met} |")
    if "precision" in record:
        p = record["precision"]
        lines.append(f"| `precision` (auto) | bf16 only if native | {p['auto']} | {p['reason']} |")
        lines.append(
            f"| fp32 / bf16 matmul GFLOP/s | | {p['fp32_matmul_gflops']:.1f} / {p['bf16_matmul_gflops']:.1f} "
            "| |"
        )
    if "memory" in record:
        mem = record["memory"]
        lines.append(f"| `memory` train step, MiB peak RSS | | {mem['train_step_peak_rss_mib']:.0f} | |")
        lines.append(
            f"| `memory` agent at {mem['agent_steps']} steps, MiB | | {mem['agent_peak_rss_mib']:.0f} | |"
        )
    if "cli_help" in record:
        c = record["cli_help"]
        lines.append(
            f"| slowest `liam ... --help`, s | < 2 | {c['slowest_s']:.2f} | "
            f"{'yes' if c['slowest_s'] < 2 else 'no'} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="smaller batches, fewer repeats (~5 min)")
    parser.add_argument("--json", type=Path, help="write the ten headline figures here")
    parser.add_argument("--details", type=Path, help="write every measured number here")
    parser.add_argument("--markdown", type=Path, help="write the table of figures and goals here")
    parser.add_argument("--only", nargs="+", choices=SECTIONS, default=list(SECTIONS), help="sections to run")
    args = parser.parse_args(argv)
    for path in (args.json, args.details, args.markdown):
        if path is not None and not path.parent.is_dir():
            parser.error(f"{path}: folder {path.parent} does not exist")
    record = run(args.only, args.quick)
    summary = headline(record)
    if args.details:
        args.details.write_text(json.dumps(record, indent=2) + "\n", encoding="utf-8")
    if args.json:
        args.json.write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    if args.markdown:
        args.markdown.write_text(markdown(record), encoding="utf-8")
    print(json.dumps(summary, indent=2))
    print(markdown(record))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
