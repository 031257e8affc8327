"""results.json and the Markdown results table (model beside its action-history baselines).

results.json: {split: {"accuracy", "macro_f1", "per_class", "num_steps", "change_accuracy",
"continuation_accuracy", "change_steps", "continuation_steps", "baselines": {name: {"accuracy", "macro_f1",
"change_accuracy", ...}}, optionally "matching": {"i2a_accuracy", "t2i_accuracy", ...}}}. Numbers are
fractions; the tables show percentages. Macro-F1 is over the real classes that occur (docs/design.md 5.3),
said in the table.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

F1_NOTE = (
    "Accuracy / macro-F1 (%), teacher-forced per step; macro-F1 averages the per-class F1 over the "
    "real classes (12 actions + <<stop>>) that occur in truth or predictions."
)


CHANGE_NOTE = (
    "Accuracy (%) at the expert's changes of action (steps whose action differs from the previous one, and "
    "each episode's first) and on its continuations (every other step), teacher-forced: a policy that "
    "repeats its previous action is right on every continuation and wrong at every change."
)


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.2f}"


def change_table(results: dict[str, Any], model_name: str = "LIAM") -> list[str]:
    """The lines of the changes / continuations table (model, then baselines); none without those figures."""
    splits = [s for s in results if isinstance(results[s], dict) and "change_accuracy" in results[s]]
    if not splits:
        return []
    names = [model_name] + list(results[splits[0]].get("baselines", {}))
    header = "| predictor | " + " | ".join(f"{s} changes | {s} continuations" for s in splits) + " |"
    lines = [CHANGE_NOTE, "", header, "|---|" + "---:|---:|" * len(splits)]
    for name in names:
        cells = []
        for s in splits:
            r = results[s] if name == model_name else results[s].get("baselines", {}).get(name, {})
            cells += [_pct(r.get("change_accuracy")), _pct(r.get("continuation_accuracy"))]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return lines


def results_table(results: dict[str, Any], model_name: str = "LIAM") -> str:
    """Markdown table: one row per predictor (model, then baselines), one column pair per split."""
    splits = [s for s in results if isinstance(results[s], dict) and "accuracy" in results[s]]
    lines: list[str] = []
    if splits:
        ablations = list(results[splits[0]].get("ablations", {}))
        names = [model_name] + ablations + [b for b in results[splits[0]].get("baselines", {})]
        header = "| predictor | " + " | ".join(f"{s} acc | {s} F1" for s in splits) + " |"
        lines += [F1_NOTE, "", header, "|---|" + "---:|---:|" * len(splits)]
        for name in names:
            cells = []
            for s in splits:
                if name == model_name:
                    r = results[s]
                elif name in ablations:
                    r = results[s].get("ablations", {}).get(name, {})
                else:
                    r = results[s].get("baselines", {}).get(name, {})
                cells += [_pct(r.get("accuracy")), _pct(r.get("macro_f1"))]
            label = f"{model_name}, {name}" if name in ablations else name
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
    changes = change_table(results, model_name)
    if changes:
        lines += ["", *changes]
    matching = {s: r["matching"] for s, r in results.items() if isinstance(r, dict) and "matching" in r}
    if matching:
        if lines:
            lines.append("")
        lines += [
            (
                "Matching accuracy (%) (Table 1: I2A among the unique actions of batches of 64 pairs; T2I in "
                "batches of 3 episodes of at most 21 frames)."
            ),
            "",
            "| split | I2A | T2I |",
            "|---|---:|---:|",
        ]
        for s, m in matching.items():
            lines.append(f"| {s} | {_pct(m.get('i2a_accuracy'))} | {_pct(m.get('t2i_accuracy'))} |")
    return "\n".join(lines) + "\n"


def write_results(
    results: dict[str, Any], output_dir: str | Path, model_name: str = "LIAM"
) -> tuple[Path, Path]:
    """Write results.json and results.md into `output_dir`; returns both paths."""
    out = Path(output_dir)
    out.mkdir(parents=True, exist_ok=True)
    json_path, md_path = out / "results.json", out / "results.md"
    json_path.write_text(json.dumps(results, indent=2) + "\n", encoding="utf-8")
    md_path.write_text(results_table(results, model_name), encoding="utf-8")
    return json_path, md_path
