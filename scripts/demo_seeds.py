"""The seed spread of the demo's end-to-end stage: is its lead over the baselines larger than chance?

    python scripts/demo_seeds.py --demo_out demo_out --seeds 0 1 2 3 4 [--config configs/demo.yaml]

Retrains the demo's end-to-end stage from that run's triple checkpoint once per training seed (the data, the
pre-trained CLIP and the recipe stay the run's; only the seed of the fusion model's initialisation, dropout
and batch order changes), evaluates each model on both splits, and writes `<demo_out>/results/seeds.json`
and `seeds.md`: per seed the accuracy / macro-F1 and the margin over the best action-history baseline, then
the mean and the smallest margin. Seed 0 is the demo's own seed, so its row repeats the demo's table.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import sys
from pathlib import Path
from typing import Any

from liam_hf.commands.cli import quiet_library_bars
from liam_hf.commands.configs import DemoConfig
from liam_hf.commands.demo import SPLITS, baseline_margins, train_end_to_end
from liam_hf.config_files import load_config
from liam_hf.evaluation.config import EvalConfig
from liam_hf.evaluation.evaluate import evaluate

METRICS = ("accuracy", "macro_f1")


def seed_results(cfg: DemoConfig, seed: int) -> dict[str, Any]:
    """Accuracy, macro-F1 (points) and margins per split of the end-to-end stage trained with `seed`."""
    out, data = Path(cfg.out), Path(cfg.out) / "data"
    triple = out / "pretrain_triple"
    if not (triple / "config.json").is_file():
        raise SystemExit(f"--demo_out {out}: no pretrain_triple/ model (run `liam demo --out {out}` first)")
    run = out / "seeds" / f"seed_{seed}"
    model = train_end_to_end(dataclasses.replace(cfg, seed=seed), run, data, triple)
    overrides = {"model_path": str(model), "data_source": str(data), "splits": list(SPLITS)}
    results = evaluate(load_config(EvalConfig, overrides={**overrides, "output_dir": str(run / "results")}))
    margins = baseline_margins(results)
    return {
        split: {**{k: round(100 * results[split][k], 2) for k in METRICS}, "margin": margins[split]}
        for split in SPLITS
    }


def spread_markdown(per_seed: dict[int, dict[str, Any]]) -> str:
    """Per-seed rows, then the mean and the smallest margin of each split and metric."""
    head = " | ".join(f"{s} {m}" for s in SPLITS for m in ("acc (margin)", "F1 (margin)"))
    lines = [f"| seed | {head} |", "|---|" + "---:|" * (2 * len(SPLITS))]
    for seed, r in per_seed.items():
        cells = [f"{r[s][m]:.2f} ({r[s]['margin'][m]:+.2f})" for s in SPLITS for m in METRICS]
        lines.append(f"| {seed} | " + " | ".join(cells) + " |")
    for name, pick in (("mean", statistics.mean), ("smallest margin", min)):
        cells = []
        for s in SPLITS:
            for m in METRICS:
                values = [r[s][m] for r in per_seed.values()]
                margins = [r[s]["margin"][m] for r in per_seed.values()]
                mean = f"{statistics.mean(values):.2f} " if name == "mean" else ""
                cells.append(f"{mean}({pick(margins):+.2f})")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    """Train and evaluate once per seed; write and print the table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--demo_out", required=True, help="folder of a finished `liam demo` run")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4], help="training seeds")
    parser.add_argument("--config", help="the demo config the run used (default: the built-in defaults)")
    args = parser.parse_args(argv)
    quiet_library_bars(False)  # no bars of its own, so none of datasets' or transformers' in its log either
    cfg = load_config(DemoConfig, args.config, overrides={"out": args.demo_out, "progress_bar": False})
    per_seed = {seed: seed_results(cfg, seed) for seed in args.seeds}
    results = Path(args.demo_out) / "results"
    results.mkdir(parents=True, exist_ok=True)
    (results / "seeds.json").write_text(json.dumps(per_seed, indent=2) + "\n", encoding="utf-8")
    table = spread_markdown(per_seed)
    (results / "seeds.md").write_text(table, encoding="utf-8")
    print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
