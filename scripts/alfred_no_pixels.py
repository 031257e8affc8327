"""Real ALFRED without pixels: train each model row on the train split, evaluate on valid_seen / valid_unseen.

    python scripts/alfred_no_pixels.py --data_source DIR [--recipe cpu] [--rows NAME ...] [--seeds K ...]

Each row is a config under configs/ (the paper-size GPU recipe; `--recipe cpu` applies the smaller CPU recipe
of CPU_RECIPE on top). Trains into `<out>/<row>-seed<k>` (git-ignored `runs/` by default; a finished model
there is reused), evaluates teacher-forced on one annotation per trial with text features from the text
cache (the text tower never runs twice for a word), fits the action-history baselines on the train split's
action sequences, and merges the numbers into `results/alfred_no_pixels.json`:
`{split: {"models": {name: {accuracy, macro_f1, per_class_f1}}, "baselines": {name: {accuracy, macro_f1}}}}`.
`scripts/alfred_results_md.py` writes RESULTS.md from that file.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
CONFIGS = REPO / "configs"
ROWS = {
    "actions_only": "alfred_actions_only.yaml",
    "lang_actions": "alfred_lang_actions.yaml",
    "lang_actions_k0": "alfred_lang_actions_k0.yaml",
    "lang_actions_map": "alfred_lang_actions_map.yaml",
    "lang_actions_map_objects": "alfred_lang_actions_map_objects.yaml",
    "lang_actions_map_objects_k0": "alfred_lang_actions_map_objects_k0.yaml",
}
SPLITS = ("valid_seen", "valid_unseen")
BASELINE_ORDERS = (1, 3, 5, 9)
#: The CPU recipe (one core per run): width 128, no dropout, a high learning rate, fp32, and 1,500 steps of 16
#: annotations (24,000 annotations drawn by the seeded data order from all 21,025: about 1.14 epochs). The map
#: rows take MAP_ROW_STEPS steps instead, so that they too finish in 45 minutes.
CPU_RECIPE: dict[str, Any] = {
    "annotations": "all",
    "max_steps": 1500,
    "batch_size": 16,
    "learning_rate": 3e-3,
    "min_learning_rate": 3e-4,
    "warmup_steps": 50,
    "mixed_precision": "no",
    "num_workers": 0,
    "save_steps": 0,
    "log_with": "none",
    "progress_bar": False,
    "logging_steps": 100,
    "model": {
        "hidden_size": 128,
        "intermediate_size": 256,
        "num_attention_heads": 4,
        "adapter_hidden_size": 128,
        "attention_dropout": 0.0,
        "dropout": 0.0,
        "adapter_dropout": 0.0,
    },
}
#: Steps of the CPU recipe for the rows with a map: the map encoder's convolutions over every step's map and
#: rasterising those maps make a step about 8x dearer than without (5.3 s vs 0.67 s here, one thread).
MAP_ROW_STEPS = 360
MAP_ROWS = ("lang_actions_map", "lang_actions_map_objects", "lang_actions_map_objects_k0")

logger = logging.getLogger("alfred_no_pixels")


#: How a model's name in the results adds a recipe variant and a seed to its row: `row@tag-seedK`.
TAG_SEPARATOR, SEED_SEPARATOR = "@", "-seed"


def row_name(row: str, tag: str | None) -> str:
    """A row's name in the results: the row, or `row@tag` for a variant of the recipe (e.g. fewer steps)."""
    return row if tag is None else f"{row}{TAG_SEPARATOR}{tag}"


def model_name(row: str, tag: str | None, seed: int) -> str:
    """A run's name in the results: `row_name`, then `-seedK` for every seed but 0."""
    return row_name(row, tag) + ("" if seed == 0 else f"{SEED_SEPARATOR}{seed}")


def cpu_recipe(row: str) -> dict[str, Any]:
    """The CPU recipe's overrides for one row (the map rows take fewer steps)."""
    return {**CPU_RECIPE, "max_steps": MAP_ROW_STEPS} if row in MAP_ROWS else dict(CPU_RECIPE)


def train_config(row: str, args: argparse.Namespace, seed: int) -> Any:
    """The TrainConfig of one row: its config file, the recipe, and this run's data / output / seed."""
    from liam_hf.config_files import load_config
    from liam_hf.training.config import TrainConfig

    overrides: dict[str, Any] = cpu_recipe(row) if args.recipe == "cpu" else {}
    overrides.update(
        {
            "data_source": args.data_source,
            "output_dir": str(Path(args.out) / f"{row_name(row, args.tag)}{SEED_SEPARATOR}{seed}"),
            "seed": seed,
        }
    )
    if args.num_epochs is not None:
        overrides["num_epochs"] = args.num_epochs
    if args.max_steps is not None:
        overrides["max_steps"] = args.max_steps
    if args.pretrained is not None:
        overrides["model"] = {**overrides.get("model", {}), "clip_pretrained": args.pretrained}
    if args.max_episodes is not None:
        overrides["max_episodes"] = args.max_episodes
    return load_config(TrainConfig, CONFIGS / ROWS[row], overrides)


def train_row(cfg: Any) -> Path:
    """Train unless a finished model is already in the output folder."""
    from liam_hf.loading import TRAINING_CONFIG_FILE
    from liam_hf.training.trainer import train

    out = Path(cfg.output_dir)
    if (out / TRAINING_CONFIG_FILE).is_file() and (out / "config.json").is_file():
        logger.info("reusing the finished model in %s", out)
        return out
    start = time.perf_counter()
    train(cfg)
    (out / "train_seconds.json").write_text(json.dumps({"seconds": time.perf_counter() - start}))
    return out


def evaluate_row(model_dir: Path, data_source: str) -> dict[str, dict[str, Any]]:
    """accuracy, macro-F1 and per-class F1 per validation split (one annotation per trial)."""
    from liam_hf.data.rows import load_rows
    from liam_hf.evaluation.evaluate import teacher_forced_predictions, text_features_for
    from liam_hf.evaluation.metrics import action_metrics
    from liam_hf.loading import load_model

    _, model, processor, train_cfg = load_model(str(model_dir))
    classes = tuple(train_cfg.get("map_object_classes", []))
    out = {}
    for split in SPLITS:
        rows = load_rows(data_source, split, annotations="first")
        truth, pred = teacher_forced_predictions(
            model,
            processor,
            rows,
            batch_size=16,
            map_object_classes=classes,
            mixed_precision="no",
            features=text_features_for(model, processor, rows),
        )
        m = action_metrics(truth, pred)
        out[split] = {
            "accuracy": m["accuracy"],
            "macro_f1": m["macro_f1"],
            "per_class_f1": {name: v["f1"] for name, v in m["per_class"].items()},
        }
    return out


def baselines(data_source: str) -> dict[str, dict[str, Any]]:
    """The action-history baselines fitted on train (all annotations), scored one row per trial."""
    from liam_hf.data.rows import load_rows
    from liam_hf.evaluation.evaluate import baseline_metrics, fit_baselines

    train_actions = [a for a in load_rows(data_source, "train")["actions"] if a]
    fitted = fit_baselines(train_actions, list(BASELINE_ORDERS))
    return {
        split: baseline_metrics(fitted, list(load_rows(data_source, split, annotations="first")["actions"]))
        for split in SPLITS
    }


def merge_results(path: Path, models: dict[str, dict], base: dict | None, meta: dict[str, Any]) -> None:
    """Fold this invocation's numbers into the results file (written atomically) and its run notes."""
    import fcntl

    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.with_suffix(".lock"), "w") as lock:  # several invocations may run side by side
        fcntl.flock(lock, fcntl.LOCK_EX)
        _merge_locked(path, models, base, meta)


def _merge_locked(path: Path, models: dict[str, dict], base: dict | None, meta: dict[str, Any]) -> None:
    results = json.loads(path.read_text()) if path.is_file() else {}
    for split in SPLITS:
        entry = results.setdefault(split, {"models": {}, "baselines": {}})
        for name, per_split in models.items():
            entry["models"][name] = per_split[split]
        if base is not None:
            entry["baselines"] = base[split]
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(results, indent=1, sort_keys=True) + "\n")
    tmp.replace(path)
    notes_path = path.with_name(path.stem + "_runs.json")
    notes = json.loads(notes_path.read_text()) if notes_path.is_file() else {}
    notes.update(meta)
    notes_path.write_text(json.dumps(notes, indent=1, sort_keys=True) + "\n")


def cpu_model() -> str:
    """`lscpu`'s model name (the figures depend on it)."""
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
        return next(line.split(":", 1)[1].strip() for line in out.splitlines() if "Model name" in line)
    except (OSError, subprocess.CalledProcessError, StopIteration):
        return platform.processor() or "unknown"


def code_commit() -> str | None:
    """The git commit the run's code comes from (None outside a git checkout): numbers repeat per commit."""
    try:
        out = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True, check=True).stdout.strip()  # fmt: skip
        dirty = subprocess.run(["git", "-C", str(REPO), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, check=True).stdout.strip()  # fmt: skip
    except (OSError, subprocess.CalledProcessError):
        return None
    return out + ("+edits" if dirty else "")


def torch_threads() -> int:
    """The intra-op threads torch used for this run (OMP_NUM_THREADS decides it)."""
    import torch

    return torch.get_num_threads()


def main(argv: list[str] | None = None) -> int:
    """Train and evaluate the chosen rows and seeds, writing their results; returns the exit status."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data_source", required=True, help="ALFRED folder (json_2.1.0 + layouts)")
    parser.add_argument("--rows", nargs="+", choices=sorted(ROWS), default=list(ROWS))
    parser.add_argument("--seeds", nargs="+", type=int, default=[0])
    parser.add_argument("--recipe", choices=("cpu", "gpu"), default="cpu")
    parser.add_argument("--num_epochs", type=int, default=None, help="override the recipe's epochs")
    parser.add_argument("--max_steps", type=int, default=None, help="override the recipe's steps")
    parser.add_argument("--pretrained", default=None, help="open_clip pretrained tag or checkpoint file")
    parser.add_argument("--max_episodes", type=int, default=None, help="train on the first N rows only")
    parser.add_argument(
        "--out", default=str(REPO / "runs" / "alfred_no_pixels"), help="run folders (ignored)"
    )
    parser.add_argument("--results", default=str(REPO / "results" / "alfred_no_pixels.json"))
    parser.add_argument(
        "--skip_baselines", action="store_true", help="keep the baselines already in --results"
    )
    parser.add_argument(
        "--tag", default=None, help="name the rows ROW@TAG (a recipe variant: --max_steps 450 --tag 450steps)"
    )
    parser.add_argument("--baselines_only", action="store_true", help="fit and score the baselines only")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    if not (Path(args.data_source) / "json_2.1.0").is_dir() and Path(args.data_source).name != "json_2.1.0":
        parser.error(f"--data_source {args.data_source}: expected an ALFRED folder holding json_2.1.0/")
    base = None if args.skip_baselines else baselines(args.data_source)
    if args.baselines_only:
        merge_results(Path(args.results), {}, base, {})
        return 0
    for row in args.rows:
        for seed in args.seeds:
            name = model_name(row, args.tag, seed)
            cfg = train_config(row, args, seed)
            model_dir = train_row(cfg)
            start = time.perf_counter()
            scores = evaluate_row(model_dir, args.data_source)
            seconds = json.loads((model_dir / "train_seconds.json").read_text())["seconds"]
            meta = {
                name: {
                    "config": f"configs/{ROWS[row]}",
                    "recipe": args.recipe,
                    "seed": seed,
                    "overrides": cpu_recipe(row) if args.recipe == "cpu" else {},
                    "num_epochs": cfg.num_epochs,
                    "max_steps": cfg.max_steps,
                    "annotations": cfg.annotations,
                    "max_episodes": cfg.max_episodes,
                    "train_seconds": round(seconds, 1),
                    "eval_seconds": round(time.perf_counter() - start, 1),
                    "cpu": cpu_model(),
                    "torch_threads": torch_threads(),
                    "commit": code_commit(),
                    "load_average_1min": round(os.getloadavg()[0], 2),
                    "command": "python scripts/alfred_no_pixels.py " + " ".join(argv or sys.argv[1:]),
                }
            }
            merge_results(Path(args.results), {name: scores}, base, meta)
            logger.info("%s: %s", name, json.dumps({s: scores[s]["accuracy"] for s in SPLITS}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
