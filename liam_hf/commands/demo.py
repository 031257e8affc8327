"""`liam demo`: the whole pipeline offline on synthetic mini-ALFRED with a small CLIP (docs/design.md 5.2).

Generates the data, measures zero-shot matching, runs image-action pre-training, triple pre-training
(from stage 1) and end-to-end training (from stage 2, CLIP frozen), evaluates on valid_seen and
valid_unseen against the action-history baselines, rolls the model out in closed loop on valid_unseen
beside the baseline policies (`liam rollout`), and prints the results tables. Nothing is downloaded.
"""

from __future__ import annotations

import copy
import json
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from liam_hf.commands.configs import DemoConfig
from liam_hf.config_files import load_config
from liam_hf.evaluation.config import EvalConfig, RolloutConfig
from liam_hf.training.config import TrainConfig

#: The demo's small CLIP (random init, trained by the two pre-training stages): 64 px frames, 4x4 patches.
DEMO_CLIP: dict[str, Any] = {
    "embed_dim": 64,
    "vision_cfg": {"image_size": 64, "layers": 2, "width": 128, "patch_size": 16},
    "text_cfg": {"context_length": 77, "vocab_size": 49408, "width": 64, "heads": 2, "layers": 1},
}

DEMO_MODEL: dict[str, Any] = {
    "clip_model_name": "demo-small",
    "clip_model_config": DEMO_CLIP,
    "hidden_size": 128,
    "num_hidden_layers": 2,
    "num_attention_heads": 4,
    "intermediate_size": 256,
    "adapter_hidden_size": 64,
    "max_position_embeddings": 512,
    "language_granularity": "sentence",
    # every previous action token, not only a_{t-1} (docs/design.md 1.4's k = 0): the synthetic tasks'
    # open / put / close sequences need more history than one action, and the k-gram baselines have it
    "num_input_actions": 0,
}


def _stage_config(cfg: DemoConfig, stage: str, out: Path, data: Path, **values: Any) -> TrainConfig:
    model = copy.deepcopy(DEMO_MODEL)
    model.update(values.pop("model", {}))
    base = {
        "stage": stage,
        "data_source": str(data),
        "output_dir": str(out),
        "model": model,
        "seed": cfg.seed,
        "mixed_precision": cfg.mixed_precision,
        "progress_bar": cfg.progress_bar,
        "save_steps": 0,
        "logging_steps": 10,
        "warmup_steps": 5,
        "overwrite": True,  # a demo run replaces the previous demo's runs
    }
    base.update(values)
    return load_config(TrainConfig, overrides=base)


SPLITS = ("valid_seen", "valid_unseen")


def _evaluate(cfg: DemoConfig, model_path: Path, data: Path, out: Path) -> dict[str, Any]:
    """`liam evaluate` on both splits, plus the model with instructions swapped and with frames blanked."""
    from liam_hf.data.rows import load_rows
    from liam_hf.evaluation.ablations import ablation_metrics
    from liam_hf.evaluation.evaluate import evaluate
    from liam_hf.evaluation.report import write_results
    from liam_hf.loading import load_model

    overrides = {"model_path": str(model_path), "data_source": str(data), "splits": list(SPLITS)}
    overrides.update(output_dir=str(out), mixed_precision=cfg.mixed_precision)
    results = evaluate(load_config(EvalConfig, overrides=overrides))
    _, model, processor, _ = load_model(str(model_path))
    for split in SPLITS:
        rows = load_rows(str(data), split, annotations="first")
        results[split]["ablations"] = ablation_metrics(
            model, processor, rows, mixed_precision=cfg.mixed_precision
        )
    write_results(results, out)
    return results


def baseline_margins(results: dict[str, Any]) -> dict[str, dict[str, float]]:
    """Per split, the model's lead in points over the best action-history baseline (accuracy, macro-F1)."""
    out = {}
    for split in SPLITS:
        r = results[split]
        out[split] = {
            key: round(100 * (r[key] - max(b[key] for b in r["baselines"].values())), 2)
            for key in ("accuracy", "macro_f1")
        }
    return out


def _closed_loop(cfg: DemoConfig, model_path: Path, data: Path, out: Path) -> dict[str, Any]:
    """`liam rollout` of the demo model and the baseline policies on valid_unseen, all trials at once."""
    from liam_hf.evaluation.rollout import rollout

    overrides = {
        "model_path": str(model_path),
        "data_source": str(data),
        "splits": ["valid_unseen"],
        "num_envs": cfg.num_valid,
        "seed": cfg.seed,
        "output_dir": str(out / "rollout"),
        "progress_bar": cfg.progress_bar,
    }
    return rollout(load_config(RolloutConfig, overrides=overrides))


def closed_loop_summary(closed_loop: dict[str, Any]) -> dict[str, Any]:
    """The rollout's overall metrics per policy, and whether the model beats every baseline policy.

    The model must succeed more often than each baseline (the expert, an upper bound, aside).
    """
    metrics = {
        name: {k: v for k, v in entry["metrics"].items() if k != "per_task_type"}
        for name, entry in closed_loop["valid_unseen"].items()
    }
    rates = {name: m["success_rate"] for name, m in metrics.items()}
    beats = all(rates["liam"] > rate for name, rate in rates.items() if name not in ("liam", "expert"))
    return {"closed_loop_valid_unseen": metrics, "closed_loop_beats_every_baseline": beats}


#: Optimiser settings of the two pre-training stages (the demo's small CLIP learns from scratch).
PRETRAIN_SETTINGS: dict[str, dict[str, Any]] = {
    "image-action": {"batch_size": 64, "learning_rate": 1e-3, "weight_decay": 0.2},
    "triple": {"batch_size": 3, "learning_rate": 5e-4, "weight_decay": 0.2, "max_frames": 32},
}

Lap = Callable[[str, float], None]


def _synthetic_data(cfg: DemoConfig, data: Path) -> None:
    """Generate the synthetic mini-ALFRED into `data`, unless a previous demo left it there."""
    from liam_hf.synthetic import generate_synthetic_alfred

    if not (data / "json_2.1.0" / "train").is_dir():
        generate_synthetic_alfred(
            data,
            num_train=cfg.num_train,
            num_valid=cfg.num_valid,
            seed=cfg.seed,
            num_floor_plans=cfg.num_floor_plans,
            overwrite=True,
        )


def _pretrain(cfg: DemoConfig, out: Path, data: Path, lap: Lap) -> tuple[Any, dict[str, Any]]:
    """Zero-shot matching, image-action then triple pre-training, and the matching accuracies of both.

    Returns the triple stage's model folder and the valid_seen matching accuracies of each model.
    """
    import torch

    from liam_hf.data.rows import load_rows
    from liam_hf.evaluation.evaluate import matching_accuracies
    from liam_hf.modeling.modeling_liam import LiamForContrastivePretraining
    from liam_hf.training.trainer import build_model, train

    image_action = dict(PRETRAIN_SETTINGS["image-action"], max_steps=cfg.image_action_steps)
    ia_cfg = _stage_config(cfg, "image-action", out / "pretrain_image_action", data, **image_action)
    valid = load_rows(str(data), "valid_seen", annotations="first")
    precision = {"mixed_precision": cfg.mixed_precision}

    t = time.perf_counter()
    torch.manual_seed(cfg.seed)
    zero_model, processor = build_model(ia_cfg)
    zero_model.config.pretraining_stage = "triple"
    matching = {"zero-shot": matching_accuracies(zero_model, processor, valid, **precision)}
    del zero_model
    lap("zero-shot matching", t)

    t = time.perf_counter()
    ia = train(ia_cfg)
    lap("pre-training, image-action", t)
    t = time.perf_counter()
    triple = dict(PRETRAIN_SETTINGS["triple"], max_steps=cfg.triple_steps, init_from=str(ia))
    tri = train(_stage_config(cfg, "triple", out / "pretrain_triple", data, **triple))
    lap("pre-training, triple", t)
    t = time.perf_counter()
    for name, path in (("image-action", ia), ("triple", tri)):
        model = LiamForContrastivePretraining.from_pretrained(path)
        if name == "image-action":
            model.config.pretraining_stage = "image-action"
        matching[name] = matching_accuracies(model, processor, valid, **precision)
    lap("matching accuracies", t)
    return tri, matching


def train_end_to_end(cfg: DemoConfig, out: Path, data: Path, tri: Any) -> Any:
    """End-to-end training from the triple stage (CLIP frozen); returns the model folder."""
    from liam_hf.training.trainer import train

    return train(
        _stage_config(
            cfg,
            "train",
            out / "train",
            data,
            batch_size=cfg.train_batch_size,
            max_steps=cfg.train_steps,
            learning_rate=cfg.train_learning_rate,
            min_learning_rate=cfg.train_learning_rate / 10,
            weight_decay=0.01,
            # episodes of similar length batched together: less padding, faster steps
            # (benchmarks/group_by_length.py)
            group_by_length=True,
            init_from=str(tri),
            model={"use_map": cfg.use_map},
        )
    )


def beats_every_baseline(results: dict[str, Any]) -> dict[str, bool]:
    """Per split, whether the model beats every action-history baseline on both accuracy and macro-F1."""
    beats = {}
    for split in SPLITS:
        r = results[split]
        beats[split] = all(
            r["accuracy"] > b["accuracy"] and r["macro_f1"] > b["macro_f1"] for b in r["baselines"].values()
        )
    return beats


def _results_markdown(
    results: dict[str, Any], matching: dict[str, Any], closed_loop: dict[str, Any] | None
) -> str:
    """The results tables: teacher-forced metrics, matching accuracies, and the closed loop when run."""
    from liam_hf.evaluation.report import results_table
    from liam_hf.evaluation.rollout import rollout_table

    matching_md = [
        "",
        (
            "Matching accuracy (%) on valid_seen (Table 1 protocol: I2A in batches of 64 pairs, T2I in "
            "batches of 3 episodes of at most 21 frames):"
        ),
        "",
        "| model | I2A | T2I |",
        "|---|---:|---:|",
    ]
    for name, m in matching.items():
        t2i = f"{100 * m['t2i_accuracy']:.2f}" if "t2i_accuracy" in m else "-"
        matching_md.append(f"| {name} | {100 * m['i2a_accuracy']:.2f} | {t2i} |")
    table = results_table(results) + "\n".join(matching_md) + "\n"
    if closed_loop is not None:
        table += "\nClosed loop (`liam rollout`, the policy's own actions fed back):\n\n" + rollout_table(
            closed_loop
        )
    return table


def _cpu_seconds() -> float:
    """User + system CPU seconds of this process and of its finished children (the generator's workers)."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``), its logical core count and the flags that decide bf16."""
    info = Path("/proc/cpuinfo")
    text = info.read_text() if info.exists() else ""
    name = next((ln.split(":", 1)[1].strip() for ln in text.splitlines() if ln.startswith("model name")), "?")
    flags = next((ln.split(":", 1)[1].split() for ln in text.splitlines() if ln.startswith("flags")), [])
    marks = [f for f in ("avx512f", "amx_bf16", "avx512_bf16") if f in flags]
    return f"{name}, {os.cpu_count()} logical cores, flags: {' '.join(marks) or 'none of avx512f/amx/bf16'}"


def run_demo(cfg: DemoConfig) -> dict[str, Any]:
    """Run the demo; returns the results dict (also written to <out>/results/results.json)."""
    from liam_hf.precision import decide_precision, default_device_type, model_width

    t0, cpu0, load0 = time.perf_counter(), _cpu_seconds(), round(os.getloadavg()[0], 2)
    out = Path(cfg.out)
    data = out / "data"
    timings: dict[str, float] = {}
    width = model_width(DEMO_MODEL)
    precision, why = decide_precision(cfg.mixed_precision, default_device_type(), width=width)
    print(
        f"[demo] mixed precision {cfg.mixed_precision} -> {'fp32' if precision == 'no' else precision} "
        f"({why})"
    )

    cpu_times: dict[str, float] = {}
    cpu_mark = [_cpu_seconds()]

    def lap(name: str, start: float) -> None:
        timings[name] = round(time.perf_counter() - start, 1)
        now = _cpu_seconds()
        cpu_times[name], cpu_mark[0] = round(now - cpu_mark[0], 1), now
        print(f"[demo] {name}: {timings[name]:.1f} s (CPU {cpu_times[name]:.1f} s)", flush=True)

    t = time.perf_counter()
    _synthetic_data(cfg, data)
    lap("synthetic data", t)
    tri, matching = _pretrain(cfg, out, data, lap)
    t = time.perf_counter()
    e2e = train_end_to_end(cfg, out, data, tri)
    lap("end-to-end training", t)

    t = time.perf_counter()
    results = _evaluate(cfg, e2e, data, out / "results")
    lap("evaluation (with the two ablations)", t)
    closed_loop = None
    if cfg.rollout:
        t = time.perf_counter()
        closed_loop = _closed_loop(cfg, e2e, data, out)
        lap("closed-loop rollout", t)
    beats = beats_every_baseline(results)
    summary = {
        "wall_time_s": round(time.perf_counter() - t0, 1),
        "timings_s": timings,
        # CPU seconds of this process and its workers per step, and the load the machine had: on a shared
        # machine the wall times above depend on what else runs
        "cpu_time_s": round(_cpu_seconds() - cpu0, 1),
        "cpu_timings_s": cpu_times,
        "load_average_start_end": [load0, round(os.getloadavg()[0], 2)],
        "cpu": cpu_model(),
        "matching_valid_seen": matching,
        "beats_every_baseline": beats,
        "margin_over_best_baseline_points": baseline_margins(results),
        "mixed_precision": precision,
    }
    if closed_loop is not None:
        summary.update(closed_loop_summary(closed_loop))
    (out / "results" / "demo_summary.json").write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    table = _results_markdown(results, matching, closed_loop)
    (out / "results" / "results.md").write_text(table, encoding="utf-8")
    print()
    print(table)
    print(f"beats every action-history baseline (accuracy and macro-F1): {json.dumps(beats)}")
    print(f"margin over the best baseline, points: {json.dumps(summary['margin_over_best_baseline_points'])}")
    print(
        f"demo wall time: {summary['wall_time_s']:.1f} s (CPU {summary['cpu_time_s']:.1f} s, load average "
        f"{load0} at the start; {summary['cpu']}); outputs in {out}"
    )
    results["demo"] = summary
    return results
