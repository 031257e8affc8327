"""Write README's "The demo's numbers" section from one `liam demo` run's results.

    python scripts/demo_readme.py [--demo_out DIR]   # copies DIR/results/* into results/demo/, then writes

The section is rendered from results/demo/ (the run's `results.md`, `results.json` and `demo_summary.json`,
copied by `--demo_out`), so every number in it comes from that run; tests/test_results_scripts.py checks
that README.md holds exactly what this script renders from the committed files.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import textwrap
from pathlib import Path
from typing import Any

import yaml

from liam_hf.commands.demo import SPLITS
from liam_hf.evaluation.report import CHANGE_NOTE

REPO = Path(__file__).resolve().parent.parent
DEMO_RESULTS = REPO / "results" / "demo"
RUN_FILES = ("results.md", "results.json", "demo_summary.json")
#: Written into the run's results folder by scripts/demo_seeds.py and by scripts/instruction_probe.py (its
#: --json) when they ran on the demo.
SEED_FILES = ("seeds.md", "seeds.json")
PROBE_FILE = "instruction_probe.json"
SECTION_START = "### The demo's numbers\n\n"
SECTION_END = "The demo lets each step see all previous actions"
#: Issue 12's goals for the demo: wall time, and the lead over every baseline in points.
GOAL_SECONDS, GOAL_MARGIN_POINTS = 300, 2.0
ABLATIONS = ("instructions of another episode", "frames blanked")
CHANGE_TABLE = "| predictor | valid_seen changes"


def _fill(text: str) -> str:
    return textwrap.fill(text, 110, break_on_hyphens=False)


def _table(markdown: str, first_cell: str) -> str:
    """The Markdown table (or bold heading and table) of results.md that starts with `first_cell`."""
    start = markdown.index(first_cell)
    end = markdown.find("\n\n", start)
    return markdown[start : None if end < 0 else end]


def _margins(summary: dict[str, Any]) -> str:
    m = summary["margin_over_best_baseline_points"]
    lead = ", ".join(f"{s} {m[s]['accuracy']:+.2f} / {m[s]['macro_f1']:+.2f}" for s in SPLITS)
    beats = all(summary["beats_every_baseline"][s] for s in SPLITS)
    goal = all(min(m[s].values()) >= GOAL_MARGIN_POINTS for s in SPLITS)
    return (
        f"Margin over the best action-history baseline, points of accuracy / macro-F1: {lead}. The model "
        f"{'beats' if beats else 'does not beat'} every baseline on both splits; issue 12's goal of "
        f"{GOAL_MARGIN_POINTS:g} points of both on both splits is {'met' if goal else 'not met'}."
    )


def _changes(markdown: str) -> list[str]:
    """The note and table of accuracy at changes / continuations, where the run's results.md has them."""
    if CHANGE_TABLE not in markdown:  # results of a run from before that table
        return []
    return [_fill(_table(markdown, CHANGE_NOTE)), _table(markdown, CHANGE_TABLE)]


def _ablations(results: dict[str, Any]) -> str:
    costs = []
    for name in ABLATIONS:
        drops = [100 * (results[s]["accuracy"] - results[s]["ablations"][name]["accuracy"]) for s in SPLITS]
        costs.append(f"{name} cost {drops[0]:.2f} / {drops[1]:.2f} points of accuracy")
    return "On valid_seen / valid_unseen, " + "; ".join(costs) + "."


def _closed_loop(summary: dict[str, Any]) -> str:
    loop = summary.get("closed_loop_valid_unseen")
    if not loop:
        return "The run made no closed-loop rollout."
    others = {n: m for n, m in loop.items() if n not in ("liam", "expert")}
    model = loop["liam"]
    best = max(others, key=lambda n: (others[n]["success_rate"], n))
    unmet = model.get("success_rate_goal_unmet_at_start", 0.0)
    return (
        f"In closed loop the model succeeds on {100 * model['success_rate']:.1f}% of the valid_unseen trials "
        f"({100 * unmet:.1f}% of the {model['num_episodes'] - model.get('goal_met_at_start', 0)} whose goal "
        f"does not hold at the start), the best baseline policy (`{best}`) on "
        f"{100 * others[best]['success_rate']:.1f}%: the demo model "
        f"{'does' if summary['closed_loop_beats_every_baseline'] else 'does not'} succeed more often than "
        "every baseline policy."
    )


def _time(summary: dict[str, Any]) -> str:
    stages = ", ".join(f"{k} {v:.1f} s" for k, v in summary["timings_s"].items())
    load = summary["load_average_start_end"]
    seconds = summary["wall_time_s"]
    goal = "met" if seconds <= GOAL_SECONDS else "not met"
    return (
        f"Time: {seconds:.0f} s in all ({stages}); {summary['cpu_time_s']:.0f} CPU seconds; 1-minute load "
        f"average {load[0]} at the start and {load[1]} at the end; precision "
        f"{'fp32' if summary['mixed_precision'] == 'no' else summary['mixed_precision']} (`auto`); on "
        f"{summary['cpu']}. Issue 12's goal of {GOAL_SECONDS} s is {goal}."
    )


def _seeds(demo_results: Path) -> list[str]:
    """The seed-spread paragraph and table, when scripts/demo_seeds.py ran on this demo."""
    if not (demo_results / "seeds.json").is_file():
        return []
    per_seed = json.loads((demo_results / "seeds.json").read_text())
    lead = [all(r[s]["margin"]["accuracy"] > 0 for s in SPLITS) for r in per_seed.values()]
    text = (
        f"The end-to-end stage retrained from this run's triple checkpoint with training seeds "
        f"{', '.join(per_seed)} (`python scripts/demo_seeds.py --demo_out demo_out --seeds "
        f"{' '.join(per_seed)}`; accuracy / macro-F1, the margin over the best baseline in brackets). "
        f"{sum(lead)} of the {len(lead)} seeds {'leads' if sum(lead) == 1 else 'lead'} the best baseline's "
        "accuracy on both splits:"
    )
    return [_fill(text), (demo_results / "seeds.md").read_text().strip()]


def _probe(demo_results: Path) -> list[str]:
    """The instruction-probe paragraph, when scripts/instruction_probe.py ran on this demo's model."""
    if not (demo_results / PROBE_FILE).is_file():
        return []
    probe = json.loads((demo_results / PROBE_FILE).read_text())
    split, follows = probe["split"], probe["follows_swap"]
    text = (
        f"Does the model follow its instruction? `python scripts/instruction_probe.py --model_path "
        f"demo_out/train --data_source demo_out/data --split {split} --json "
        f"demo_out/results/{PROBE_FILE}`: of the {probe['episodes']} {split} episodes whose first action is "
        f"a turn that their first step sentence names, the model's first action is right in "
        f'{100 * probe["first_step_accuracy"]:.1f}%, and with "left" and "right" swapped in every '
        f"sentence it turns the other way in {100 * follows:.1f}%: it "
        f"{'follows' if follows >= 0.5 else 'does not follow'} the instruction's turn words. Its text tower "
        f"gives a first step sentence and its swapped twin features of cosine {probe['sentence_cosine']:.3f}"
    )
    if "readout_follows_swap" in probe:
        readout = probe["readout_follows_swap"]
        text += (
            f"; yet a linear readout of those features, fitted on the train split, names the turn in "
            f"{100 * probe['readout_accuracy']:.1f}% of the episodes and turns the other way with the "
            f"swapped words in {100 * readout:.1f}%"
        )
        if readout > follows:
            text += ": the direction reaches the fusion model, which has not learned to use it"
    text += ' (`benchmarks/BENCHMARKS.md`, "What the demo model reads of its instruction").'
    return [_fill(text)]


def render_section(demo_results: Path = DEMO_RESULTS) -> str:
    """The body of README's demo section, from the run's files in `demo_results`."""
    markdown = (demo_results / "results.md").read_text()
    results = json.loads((demo_results / "results.json").read_text())
    summary = json.loads((demo_results / "demo_summary.json").read_text())
    cfg = yaml.safe_load((REPO / "configs" / "demo.yaml").read_text())
    setup = (
        f"`liam demo --out demo_out` (`configs/demo.yaml`: {cfg['num_train']} train / {cfg['num_valid']} + "
        f"{cfg['num_valid']} valid trials, {cfg['num_floor_plans']} train floor plans, a small random-init "
        f"CLIP with a 64 px ViT, {cfg['image_action_steps']} image-action + {cfg['triple_steps']} triple "
        f"pre-training steps, {cfg['train_steps']:,} end-to-end steps of {cfg['train_batch_size']} episodes, "
        f"{'with' if cfg['use_map'] else 'no'} map, seed {cfg['seed']}). The tables are the run's "
        "`demo_out/results/results.md`, kept in `results/demo/` with its `results.json` and "
        "`demo_summary.json`; `python scripts/demo_readme.py --demo_out demo_out` writes this section from "
        "them."
    )
    parts = [
        _fill(setup),
        _table(markdown, "| predictor"),
        _fill(_margins(summary) + " " + _ablations(results)),
        *_changes(markdown),
        *_seeds(demo_results),
        _table(markdown, "Matching accuracy"),
        _table(markdown, "| model | I2A"),
        "Closed loop, the demo's closing `liam rollout` on valid_unseen:",
        _table(markdown, "**valid_unseen**"),
        _table(markdown, "| policy"),
        _fill(_closed_loop(summary)),
        *_probe(demo_results),
        _fill(_time(summary)),
    ]
    return "\n\n".join(parts) + "\n\n"


def write_readme(readme: Path, section: str) -> None:
    """Replace the body of the demo section (up to its fixed closing paragraph) by `section`."""
    text = readme.read_text()
    start = text.index(SECTION_START) + len(SECTION_START)
    end = text.index(SECTION_END, start)
    readme.write_text(text[:start] + section + text[end:])


def main(argv: list[str] | None = None) -> int:
    """Copy a run's results (when given) and write README's demo section; returns the exit status."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--demo_out", default=None, help="a `liam demo --out` folder to take results from")
    parser.add_argument("--readme", default=str(REPO / "README.md"))
    args = parser.parse_args(argv)
    if args.demo_out is not None:
        source = Path(args.demo_out) / "results"
        missing = [f for f in RUN_FILES if not (source / f).is_file()]
        if missing:
            parser.error(f"--demo_out {args.demo_out}: {source} lacks {', '.join(missing)} (a finished run?)")
        DEMO_RESULTS.mkdir(parents=True, exist_ok=True)
        for name in RUN_FILES:
            shutil.copyfile(source / name, DEMO_RESULTS / name)
        for name in (*SEED_FILES, PROBE_FILE):  # an earlier run's must not stay beside this one's
            if (source / name).is_file():
                shutil.copyfile(source / name, DEMO_RESULTS / name)
            else:
                (DEMO_RESULTS / name).unlink(missing_ok=True)
    write_readme(Path(args.readme), render_section())
    return 0


if __name__ == "__main__":
    sys.exit(main())
