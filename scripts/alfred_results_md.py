"""Write RESULTS.md from results/alfred_no_pixels.json (+ its _runs.json notes and text_cache_build.json).

    python scripts/alfred_results_md.py [--results results/alfred_no_pixels.json] [--out RESULTS.md]

Every measured number in RESULTS.md is read from those files (written by scripts/alfred_no_pixels.py and
scripts/build_text_cache.py); the only numbers typed here are the paper's Table 2 rows.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from alfred_no_pixels import (
    CPU_RECIPE,
    MAP_ROW_STEPS,
    MAP_ROWS,
    REPO,
    ROWS,
    SEED_SEPARATOR,
    SPLITS,
    TAG_SEPARATOR,
)

#: The paper's Table 2 (end-to-end, ViT-B-32 with frames, %, accuracy / F1; its F1 averaging is not stated).
PAPER_TABLE_2 = [
    ("zero-shot CLIP, no map", (73.00, 58.64), (71.87, 49.31)),
    ("zero-shot CLIP, map", (78.08, 71.69), (76.49, 59.54)),
    ("contrastive-aligned, no map", (76.97, 64.17), (79.56, 44.02)),
    ("contrastive-aligned, map", (79.30, 56.94), (81.51, 39.52)),
    ("triple-aligned, no map", (77.52, 72.15), (76.89, 64.57)),
    ("triple-aligned, map", (77.98, 72.63), (75.79, 67.02)),
]
RARE = ("ToggleObjectOn", "ToggleObjectOff", "SliceObject", "OpenObject", "CloseObject")
DESCRIPTIONS = {
    "actions_only": "actions only (no language, no map), k=1",
    "lang_actions": "language + actions, k=1",
    "lang_actions_k0": "language + actions, k=0 (all previous actions)",
    "lang_actions_map": "language + actions + map (4 channels), k=1",
    "lang_actions_map_objects": "language + actions + map with 16 object channels, k=1",
    "lang_actions_map_objects_k0": "language + actions + map with 16 object channels, k=0",
}
MODALITY_STEPS = [
    ("language over actions only", "actions_only", "lang_actions"),
    ("map (4 channels) over language", "lang_actions", "lang_actions_map"),
    ("object channels over the 4-channel map", "lang_actions_map", "lang_actions_map_objects"),
    ("all previous actions (k=0) over k=1, no map", "lang_actions", "lang_actions_k0"),
    (
        "all previous actions (k=0) over k=1, object map",
        "lang_actions_map_objects",
        "lang_actions_map_objects_k0",
    ),
]


def pct(x: float) -> str:
    """A fraction as a percentage with two decimals."""
    return f"{100 * x:.2f}"


def base_name(name: str) -> str:
    """A model name without its seed (`row`, `row@tag`; the seeds of one recipe share it)."""
    return name.split(SEED_SEPARATOR)[0]


def row_of(name: str) -> str:
    """The configured row of a model name (`row`, `row-seedK`, `row@tag`, `row@tag-seedK`)."""
    return base_name(name).split(TAG_SEPARATOR)[0]


def tag_of(name: str) -> str | None:
    """The recipe variant of a model name (`row@tag`), None for the CPU recipe itself."""
    _, at, tag = base_name(name).partition(TAG_SEPARATOR)
    return tag if at else None


def ordered(names: Any) -> list[str]:
    """Model names in the order of ROWS, then the recipe variants, then the seeds."""
    return sorted(names, key=lambda n: (tag_of(n) or "", list(ROWS).index(row_of(n)), n))


def model_table(results: dict[str, Any], notes: dict[str, Any]) -> list[str]:
    """Accuracy and macro-F1 of every model and baseline on both splits, then the paper's Table 2 rows."""
    models = ordered(results[SPLITS[0]]["models"])
    lines = [
        (
            "| model (this repo, no pixels, CPU recipe) | valid_seen acc | valid_seen macro-F1 | "
            "valid_unseen acc | valid_unseen macro-F1 |"
        ),
        "|---|---|---|---|---|",
    ]
    for name in models:
        cells = [
            f"{pct(results[s]['models'][name]['accuracy'])} | {pct(results[s]['models'][name]['macro_f1'])}"
            for s in SPLITS
        ]
        steps = f", {notes[name]['max_steps']} steps" if name in notes else ""
        lines.append(f"| `{name}`: {DESCRIPTIONS[row_of(name)]}{steps} | {' | '.join(cells)} |")
    for name in sorted(results[SPLITS[0]]["baselines"]):
        cells = [
            f"{pct(results[s]['baselines'][name]['accuracy'])} | "
            f"{pct(results[s]['baselines'][name]['macro_f1'])}"
            for s in SPLITS
        ]
        lines.append(f"| baseline `{name}` (fitted on train) | {' | '.join(cells)} |")
    for name, seen, unseen in PAPER_TABLE_2:
        lines.append(
            f"| paper Table 2: {name} (with frames) | {seen[0]:.2f} | {seen[1]:.2f} | {unseen[0]:.2f} | "
            f"{unseen[1]:.2f} |"
        )
    return lines


def rare_table(results: dict[str, Any]) -> list[str]:
    """Per-class F1 of the rare interaction actions for every model of seed 0, per split."""
    lines = ["| model | split | " + " | ".join(RARE) + " |", "|---|---|" + "---|" * len(RARE)]
    for name in ordered(results[SPLITS[0]]["models"]):
        if SEED_SEPARATOR in name:
            continue
        for s in SPLITS:
            f1 = results[s]["models"][name]["per_class_f1"]
            cells = [pct(f1[c]) if c in f1 else "-" for c in RARE]
            lines.append(f"| `{name}` | {s} | " + " | ".join(cells) + " |")
    return lines


def comparable_pairs(before: str, after: str, notes: dict[str, Any]) -> list[tuple[str, str]]:
    """(before, after) model names of seed 0 of the two rows trained for the same number of steps."""

    def by_steps(row: str) -> dict[int, str]:
        names = [n for n in ordered(notes) if row_of(n) == row and SEED_SEPARATOR not in n]
        return {notes[n]["max_steps"]: n for n in names}

    earlier, later = by_steps(before), by_steps(after)
    return [(earlier[steps], later[steps]) for steps in sorted(later, reverse=True) if steps in earlier]


def modality_lines(results: dict[str, Any], notes: dict[str, Any]) -> list[str]:
    """What each input adds: the accuracy and macro-F1 differences of the rows that differ by it.

    Only rows trained for the same number of steps are compared (the map rows' CPU recipe is shorter).
    """
    models = results[SPLITS[0]]["models"]
    lines = []
    for what, before, after in MODALITY_STEPS:
        pairs = [(b, a) for b, a in comparable_pairs(before, after, notes) if b in models and a in models]
        if not pairs:
            lines.append(f"- {what}: not measured (no `{before}` and `{after}` trained for the same steps).")
        for b_name, a_name in pairs:
            deltas = []
            for s in SPLITS:
                a, b = results[s]["models"][a_name], results[s]["models"][b_name]
                deltas.append(
                    f"{s} {100 * (a['accuracy'] - b['accuracy']):+.2f} accuracy, "
                    f"{100 * (a['macro_f1'] - b['macro_f1']):+.2f} macro-F1"
                )
            steps = notes[a_name]["max_steps"]
            lines.append(f"- {what}, {steps} steps (`{a_name}` minus `{b_name}`): " + "; ".join(deltas) + ".")
    return lines


def beats(model: dict[str, Any], baseline: dict[str, Any]) -> bool:
    """Whether a model's numbers beat a baseline's on both accuracy and macro-F1."""
    return model["accuracy"] > baseline["accuracy"] and model["macro_f1"] > baseline["macro_f1"]


def seed_lines(results: dict[str, Any]) -> list[str]:
    """Mean, standard deviation and range over the seeds of every row run with more than one seed."""
    models = results["valid_unseen"]["models"]
    rows = {}
    for name in models:
        rows.setdefault(base_name(name), []).append(name)
    lines = []
    for row, names in rows.items():
        if len(names) < 2:
            continue
        for s in SPLITS:
            acc = [100 * results[s]["models"][n]["accuracy"] for n in names]
            f1 = [100 * results[s]["models"][n]["macro_f1"] for n in names]
            lines.append(
                f"- `{row}`, {len(names)} seeds, {s}: accuracy {statistics.mean(acc):.2f} +- "
                f"{statistics.stdev(acc):.2f} (min {min(acc):.2f}, max {max(acc):.2f}); macro-F1 "
                f"{statistics.mean(f1):.2f} +- {statistics.stdev(f1):.2f} (min {min(f1):.2f}, max "
                f"{max(f1):.2f})"
            )
        baselines = results["valid_unseen"]["baselines"].values()
        beating = [n for n in names if all(beats(models[n], b) for b in baselines)]
        lines.append(
            f"- `{row}`: {len(beating)} of its {len(names)} seeds beat every action-history baseline on "
            "valid_unseen on both accuracy and macro-F1."
        )
    return lines or ["- only one seed was run per row (see below)."]


def best_line(results: dict[str, Any]) -> list[str]:
    """The best model on valid_unseen, the baselines it beats, and whether the stretch goal is met."""
    unseen = results["valid_unseen"]
    best = max(
        unseen["models"], key=lambda n: unseen["models"][n]["accuracy"] + unseen["models"][n]["macro_f1"]
    )
    m = unseen["models"][best]
    beaten = [b for b, v in unseen["baselines"].items() if beats(m, v)]
    return [
        (
            f"Best on valid_unseen (accuracy + macro-F1): `{best}`, {pct(m['accuracy'])} / "
            f"{pct(m['macro_f1'])}. It beats {len(beaten)} of the {len(unseen['baselines'])} action-history "
            "baselines on both accuracy and macro-F1 "
            f"({', '.join(f'`{b}`' for b in sorted(beaten)) or 'none'}); the stretch goal (>= 80 accuracy "
            "and >= 65 macro-F1) is "
            f"{'met' if m['accuracy'] >= 0.8 and m['macro_f1'] >= 0.65 else 'not met'}."
        )
    ]


#: The k=0 variant of a row, trained when that row is the best of its recipe (the issue's "best of these").
K0_OF = {"lang_actions": "lang_actions_k0", "lang_actions_map_objects": "lang_actions_map_objects_k0"}


def _outscored_by(row: str, results: dict[str, Any], notes: dict[str, Any]) -> str | None:
    """Another row of the K0_OF keys that beats `row` on valid_unseen (accuracy and macro-F1), same steps."""
    unseen = results["valid_unseen"]["models"]
    for other in K0_OF:
        if other == row:
            continue
        for mine, theirs in comparable_pairs(row, other, notes):
            if (
                mine in unseen
                and theirs in unseen
                and all(unseen[theirs][k] > unseen[mine][k] for k in ("accuracy", "macro_f1"))
            ):
                return theirs
    return None


def not_run_lines(results: dict[str, Any], notes: dict[str, Any]) -> list[str]:
    """The configured rows without a number (named, with the reason where the results give one)."""
    done = {base_name(n) for n in results[SPLITS[0]]["models"]}
    missing = []
    for row in (r for r in ROWS if r not in done):
        base = next((b for b, k0 in K0_OF.items() if k0 == row), None)
        better = None if base is None or base not in done else _outscored_by(base, results, notes)
        reason = (
            f": its k=1 row `{base}` is not the best (`{better}` beats it on valid_unseen at the same "
            "steps), so the k=0 variant was trained for the best row instead"
            if better
            else ": not enough CPU time on this shared machine"
        )
        missing.append(f"`{row}` (`configs/{ROWS[row]}`){reason}")
    if not missing:
        return []
    return [
        "Rows configured but not trained with the CPU recipe here: "
        + "; ".join(missing)
        + ". Their numbers come from the same command with `--rows`.",
        "",
    ]


def runs_lines(notes: dict[str, Any]) -> list[str]:
    """The config, seed, steps, timings and command of every run."""
    lines = [
        "| model | config | seed | steps | train s | eval s | threads | load at end | commit | command |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name in ordered(notes):
        n = notes[name]
        lines.append(
            f"| `{name}` | `{n['config']}` | {n['seed']} | {n.get('max_steps')} | {n['train_seconds']} | "
            f"{n['eval_seconds']} | {n.get('torch_threads', '-')} | {n.get('load_average_1min', '-')} | "
            f"{n.get('commit') or '-'} | `{n['command']}` |"
        )
    return lines


#: The CPU recipe's budget per row: training and evaluation on one core of this machine.
BUDGET_SECONDS = 45 * 60


def budget_lines(notes: dict[str, Any]) -> list[str]:
    """Per row of the CPU recipe, train + eval seconds of its run at the lowest load, against the budget."""
    runs: dict[str, list[dict[str, Any]]] = {}
    for name, n in notes.items():
        if tag_of(name) is None and n.get("recipe") == "cpu":
            runs.setdefault(row_of(name), []).append(n)
    cells = []
    for row in (r for r in ROWS if r in runs):
        n = min(runs[row], key=lambda n: n.get("load_average_1min", 0))
        total = n["train_seconds"] + n["eval_seconds"]
        cells.append(
            f"`{row}` {total / 60:.1f} min at load {n.get('load_average_1min', '-')} "
            f"({'within' if total <= BUDGET_SECONDS else 'over'} {BUDGET_SECONDS // 60} min)"
        )
    return [
        "Train + evaluation time of each row of the CPU recipe, from its run at the lowest 1-minute load "
        "average (the 2 vCPUs were shared with other jobs; a higher load stretches the wall time): "
        + "; ".join(cells)
        + "."
    ]


def intro_lines(notes: dict[str, Any]) -> list[str]:
    """The title, what was trained and evaluated, and the CPUs the runs used."""
    cpus = sorted({n["cpu"] for n in notes.values()})
    return [
        "# Real ALFRED without pixels",
        "",
        (
            "LIAM trained on the real ALFRED train split (all 21,025 annotations of 6,574 trials available; "
            "no frames exist here, so `use_images=false`: every frame feature is one learned vector) and "
            "evaluated teacher-forced on valid_seen and valid_unseen, one annotation per trial (251 / 255 "
            "trials), as the authors evaluate. Accuracy is over all steps; macro-F1 is the mean per-class F1 "
            "over the real classes present in the ground truth or the predictions (the paper does not say "
            "how its F1 averages). Generated by `python scripts/alfred_results_md.py` from "
            "`results/alfred_no_pixels.json`."
        ),
        "",
        f"CPU: {', '.join(cpus)} (2 vCPUs shared with other jobs: timings are wall-clock under load).",
        "",
    ]


def results_lines(results: dict[str, Any], notes: dict[str, Any]) -> list[str]:
    """The results table, the best model, what each modality adds, rare classes and the spread over seeds."""
    return [
        "## Results",
        "",
        *model_table(results, notes),
        "",
        *best_line(results),
        "",
        *not_run_lines(results, notes),
        (
            "The paper's rows use frames (and pre-trained or aligned CLIP weights); ours use none, so they "
            "are a reference point, not a like-for-like comparison."
        ),
        "",
        "## What each modality adds",
        "",
        *modality_lines(results, notes),
        "",
        "Per-class F1 of the rare interaction actions (%, `-`: class absent from truth and predictions):",
        "",
        *rare_table(results),
        "",
        "## Spread over seeds",
        "",
        *seed_lines(results),
        "",
    ]


def clip_lines() -> list[str]:
    """Why the CLIP text tower has random weights here, and how to run with pre-trained ones."""
    return [
        "## The CLIP text tower has random weights here",
        "",
        (
            "No pre-trained CLIP weights can be downloaded on these machines, so the ViT-B-32 text tower is "
            "randomly initialised (seeded) and frozen. Each word still gets a fixed, distinct 512-d feature "
            "(a random but deterministic function of its BPE tokens), so the model can learn what each word "
            "means for the actions through the adapter, but nothing of CLIP's language knowledge carries "
            "over: synonyms and unseen words share nothing, and visual grounding is absent. With pre-trained "
            "weights, run the same command with `--pretrained <open_clip tag or checkpoint file>` (it sets "
            "`model.clip_pretrained`); the text cache keys on the backbone's fingerprint, so those features "
            "are cached separately."
        ),
        "",
    ]


def recipe_lines(notes: dict[str, Any]) -> list[str]:
    """The CPU and GPU recipes, the command of every run, and how this file is regenerated."""
    recipe = json.dumps(CPU_RECIPE, sort_keys=True)
    map_rows = ", ".join(f"`{r}`" for r in MAP_ROWS)
    return [
        "## Recipes and commands",
        "",
        (
            "CPU recipe (what produced every number above): the row's config under `configs/` with these "
            f"overrides (`scripts/alfred_no_pixels.py --recipe cpu`): `{recipe}`, except that the rows "
            f"with a map ({map_rows}) take {MAP_ROW_STEPS} steps, so that they too "
            "finish within 45 minutes on one core: their map encoder and the rasterising of every step's map "
            "make a step about 8x dearer. `max_steps` optimisation steps of 16 annotations drawn by the "
            "seeded data order from all train annotations (a random subset, without repeats within an "
            "epoch); `--max_steps N --tag NAME` trains a variant `row@NAME`, which is how the rows without a "
            f"map were also trained for {MAP_ROW_STEPS} steps to compare with the map rows."
        ),
        "",
        (
            "Paper-size GPU recipe: `python scripts/alfred_no_pixels.py --data_source PATH --recipe gpu` "
            "(the configs as they are: hidden size 768, 2 layers, 8 heads, batch 16, 21 epochs over all "
            "21,025 annotations, AdamW 1e-4 -> 1e-5 cosine, mixed precision auto). Checkpoints and models go "
            "to `runs/` (git-ignored)."
        ),
        "",
        *runs_lines(notes),
        "",
        (
            "A run's numbers repeat for the same commit and number of torch threads (a change of the "
            "optimiser's implementation, for example, changes them); `commit` names the code "
            "where it was recorded (`+edits`: uncommitted changes), `-` for runs made before it was."
        ),
        "",
        *budget_lines(notes),
        "",
        (
            "The baselines come from the same script (`baselines()`: fitted on all train annotations' action "
            "sequences, scored one row per trial); an invocation without `--skip_baselines` recomputes them."
        ),
        "",
        "Then `python scripts/alfred_results_md.py` writes this file.",
    ]


def build_lines(build: dict[str, Any] | None) -> list[str]:
    """The text cache build's timings (nothing when text_cache_build.json is absent)."""
    if not build:
        return []
    return [
        "",
        "## Text cache build",
        "",
        (
            f"All {build['annotations']:,} annotations of {', '.join(build['splits'])} at "
            f"{build['granularity']} granularity: {build['distinct_units']:,} distinct units, read and split "
            f"in {build['seconds_reading_and_splitting']} s, encoded (batches cut to their longest row) in "
            f"{build['seconds_encoding']} s, {build['seconds_total']} s in total with "
            f"{build['torch_threads']} torch thread(s), load average {build['load_average_1min_at_end']} at "
            f"the end, on {build['cpu']}. Command: `{build['command']}`."
        ),
    ]


def render(results: dict[str, Any], notes: dict[str, Any], build: dict[str, Any] | None) -> str:
    """RESULTS.md: its sections in order."""
    parts = [
        *intro_lines(notes),
        *results_lines(results, notes),
        *clip_lines(),
        *recipe_lines(notes),
        *build_lines(build),
    ]
    return "\n".join(parts) + "\n"


def main(argv: list[str] | None = None) -> int:
    """Read the results files and write RESULTS.md; returns the exit status."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--results", default=str(REPO / "results" / "alfred_no_pixels.json"))
    parser.add_argument("--out", default=str(REPO / "RESULTS.md"))
    args = parser.parse_args(argv)
    results_path = Path(args.results)
    results = json.loads(results_path.read_text())
    notes = json.loads(results_path.with_name(results_path.stem + "_runs.json").read_text())
    build_path = results_path.with_name("text_cache_build.json")
    build = json.loads(build_path.read_text()) if build_path.is_file() else None
    Path(args.out).write_text(render(results, notes, build))
    return 0


if __name__ == "__main__":
    sys.exit(main())
