"""`liam evaluate` and `liam predict` (docs/design.md 5.3).

- Action-prediction models: teacher-forced per-step accuracy, macro-F1, per-class P/R/F1 and a confusion
  matrix per split, beside the action-history baselines fitted on the train split, on the same steps.
- Pre-training models: Table 1's matching accuracies (I2A among the unique actions of batches of 64 pairs;
  T2I in batches of 3 episodes of at most 21 frames). The batches are a seeded shuffle of the split;
  incomplete last batches are dropped (unless the split has less than one batch).
- `model_path` may also be `open_clip:<name>[:<pretrained tag or file>]`, a zero-shot model (Table 1's
  zero-shot rows).
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from liam_hf.config_files import ConfigError, check_writable_folder, tqdm_disable
from liam_hf.data.collators import EpisodeCollator, PairCollator, pair_index
from liam_hf.data.errors import DataError
from liam_hf.data.rows import frame_counts, load_rows, require_frames
from liam_hf.evaluation.baselines import HistoryBaseline
from liam_hf.evaluation.config import EvalConfig, PredictConfig
from liam_hf.evaluation.metrics import (
    action_metrics,
    change_accuracies,
    change_steps,
    confusion_matrix,
    save_confusion_matrix,
)
from liam_hf.evaluation.predictions import episode_records, predictions_path, write_predictions
from liam_hf.evaluation.report import results_table, write_results
from liam_hf.loading import CheckpointError, load_model
from liam_hf.precision import autocast, model_width
from liam_hf.processing.processing_liam import IGNORE_INDEX, NUM_REAL_ACTIONS, action_id

logger = logging.getLogger(__name__)


@torch.no_grad()
def teacher_forced_predictions(
    model: torch.nn.Module,
    processor: Any,
    rows: Any,
    *,
    batch_size: int = 8,
    map_object_classes: tuple[str, ...] = (),
    max_frames: int | None = None,
    mixed_precision: str = "auto",
    progress_bar: bool = False,
    records: list[dict[str, Any]] | None = None,
    features: Any = None,
) -> tuple[np.ndarray, np.ndarray]:
    """(y_true, y_pred) over every real step of every row.

    Predictions are the argmax over the 13 real actions with the true previous actions fed in. With `records`,
    one per-step record per row is appended to it (`liam_hf.evaluation.predictions`). `features`: a lookup
    serving cached text features (`text_features_for`), else the text tower runs.
    """
    model.eval()
    width = model_width(model.config)  # what `auto` decides for
    device = next(model.parameters()).device
    collate = EpisodeCollator(
        processor,
        use_images=model.config.use_images,
        use_map=model.config.use_map,
        map_object_classes=map_object_classes,
        max_frames=max_frames,
        features=features,
    )
    truth, preds = [], []
    starts = range(0, len(rows), batch_size)
    for start in tqdm(starts, desc="teacher-forced", unit="batch", disable=tqdm_disable(progress_bar)):
        batch_rows = [rows[i] for i in range(start, min(start + batch_size, len(rows)))]
        batch = collate(batch_rows)
        labels = batch.pop("labels")
        batch.pop("object_labels", None)
        batch = {k: v.to(device) for k, v in batch.items()}
        with autocast(mixed_precision, width=width):
            outputs = model(**batch)
        logits = outputs.action_logits
        pred = logits[..., :NUM_REAL_ACTIONS].float().argmax(-1).cpu()
        mask = labels != IGNORE_INDEX
        if records is not None:
            records += episode_records(batch_rows, mask, logits, outputs.object_logits, outputs.progress)
        truth.append(labels[mask].numpy())
        preds.append(pred[mask].numpy())
    return np.concatenate(truth), np.concatenate(preds)


def text_features_for(model: torch.nn.Module, processor: Any, rows: Any) -> Any:
    """The text cache's lookup for `rows`, or None when the towers run in the forward pass.

    A lookup serves a model that reads frozen word / sentence features without frames (encoding only units no
    run has encoded yet).
    """
    from liam_hf.data.text_cache import ROW_GRANULARITIES, text_lookup_for

    config = model.config
    if config.use_images or not config.freeze_clip or not getattr(config, "use_language", True):
        return None
    if config.language_granularity not in ROW_GRANULARITIES:
        return None
    device = next(model.parameters()).device
    return text_lookup_for(rows, model, processor, config.language_granularity, device=device)


def fit_baselines(train_actions: list[list[str]], orders: list[int]) -> list[HistoryBaseline]:
    """Action-history baselines fitted on the train split's action sequences."""
    return [HistoryBaseline(k).fit(train_actions) for k in orders]


def episode_action_ids(actions: list[list[str]], max_frames: int | None = None) -> list[list[int]]:
    """The action ids of each episode, cut to its first `max_frames` steps (the steps that are scored)."""
    return [[action_id(a) for a in (seq[:max_frames] if max_frames else seq)] for seq in actions]


def baseline_metrics(
    baselines: list[HistoryBaseline], actions: list[list[str]], max_frames: int | None = None
) -> dict[str, dict[str, Any]]:
    """Accuracy / macro-F1, and accuracy at changes / continuations, of each baseline on a split's actions."""
    episodes = episode_action_ids(actions, max_frames)
    truth = [a for ids in episodes for a in ids]
    changes = change_steps(episodes)
    out = {}
    for b in baselines:
        pred = [a for ids in episodes for a in b.predict(ids)]
        m = action_metrics(truth, pred)
        out[b.name] = {"accuracy": m["accuracy"], "macro_f1": m["macro_f1"]}
        out[b.name].update(change_accuracies(truth, pred, changes))
    return out


def _model_change_accuracies(
    y_true: np.ndarray, y_pred: np.ndarray, actions: list[list[str]], max_frames: int | None
) -> dict[str, Any]:
    """`change_accuracies` of the model's teacher-forced predictions (steps in the rows' order)."""
    episodes = episode_action_ids(actions, max_frames)
    truth = np.asarray([a for ids in episodes for a in ids], dtype=np.int64)
    if not np.array_equal(truth, y_true):  # the collator scored other steps than the rows' actions
        raise RuntimeError("teacher-forced labels differ from the rows' action sequences")
    return change_accuracies(y_true, y_pred, change_steps(episodes))


def _shuffled(n: int, seed: int) -> list[int]:
    return np.random.default_rng(seed).permutation(n).tolist()


def _batches(order: list[Any], size: int) -> list[list[Any]]:
    full = [order[i : i + size] for i in range(0, len(order) - size + 1, size)]
    return full or ([order] if order else [])


@torch.no_grad()
def matching_accuracies(
    model: torch.nn.Module,
    processor: Any,
    rows: Any,
    *,
    pairs_per_batch: int = 64,
    episodes_per_batch: int = 3,
    max_frames: int = 21,
    seed: int = 0,
    mixed_precision: str = "auto",
) -> dict[str, float]:
    """Table 1: I2A among the unique actions of batches of `pairs_per_batch` pairs.

    T2I (triple-stage models) in batches of `episodes_per_batch` episodes capped at `max_frames` frames.
    Fractions in [0, 1].
    """
    model.eval()
    width = model_width(model.config)  # what `auto` decides for
    device = next(model.parameters()).device
    result: dict[str, float] = {}
    stage = model.config.pretraining_stage
    counts = frame_counts(rows)
    pairs = pair_index({"actions": rows["actions"], "num_frames": counts})
    if not pairs:
        raise ValueError("no consecutive frame pairs to match (does the split have frames?)")
    collate = PairCollator(processor)
    correct = total = 0.0
    try:
        model.config.pretraining_stage = "image-action"  # the pair batches carry no text
        for batch_units in _batches([pairs[i] for i in _shuffled(len(pairs), seed)], pairs_per_batch):
            batch = collate([(rows[int(i)], int(t)) for i, t in batch_units])
            batch = {k: v.to(device) for k, v in batch.items()}
            with autocast(mixed_precision, width=width):
                out = model(**batch)
            correct += float(out.i2a_accuracy) * len(batch_units)
            total += len(batch_units)
    finally:
        model.config.pretraining_stage = stage
    result["i2a_accuracy"] = correct / total
    result["i2a_pairs"] = int(total)
    if stage == "triple":
        collate_ep = EpisodeCollator(
            processor, use_images=True, use_map=False, max_frames=max_frames, with_labels=False
        )
        correct = total = 0.0
        for batch_rows in _batches(_shuffled(len(rows), seed), episodes_per_batch):
            batch = collate_ep([rows[int(i)] for i in batch_rows])
            batch = {k: v.to(device) for k, v in batch.items()}
            with autocast(mixed_precision, width=width):
                out = model(**batch)
            correct += float(out.t2i_accuracy) * len(batch_rows)
            total += len(batch_rows)
        result["t2i_accuracy"] = correct / total
        result["t2i_episodes"] = int(total)
    return result


def _checked_rows(cfg: EvalConfig, split: str, kind: str, config: Any) -> Any:
    """The rows of one split, refused before any computation if this model cannot be evaluated on them."""
    rows = load_rows(cfg.data_source, split, annotations=cfg.annotations, max_episodes=cfg.max_episodes)
    where = f"{cfg.data_source} split {split!r}"
    if len(rows) == 0:
        raise DataError(f"{where} is empty")
    if kind == "action" and any(len(a) == 0 for a in rows["actions"]):
        raise DataError(
            f"{where} has episodes without actions: teacher-forced evaluation needs the expert actions "
            "(use `liam predict` for test splits)"
        )
    if kind == "pretraining" or config.use_images:
        require_frames(
            rows, where, "this model reads frames (evaluate a model trained with model.use_images=false)"
        )
    return rows


def _save_predictions(
    cfg: EvalConfig, split: str, records: list[dict[str, Any]], classes: tuple[str, ...]
) -> str:
    """Write predictions_<split>.json into cfg.output_dir; its file name (for results.json)."""
    path = write_predictions(
        predictions_path(cfg.output_dir, split),
        records,
        model_path=cfg.model_path,
        data_source=cfg.data_source,
        split=split,
        annotations=cfg.annotations,
        max_frames=cfg.max_frames,
        map_object_classes=list(classes),
    )
    return path.name


def evaluate(cfg: EvalConfig) -> dict[str, Any]:
    """Run `liam evaluate`; writes results.json, results.md and confusion matrices into cfg.output_dir."""
    if not cfg.model_path:
        raise CheckpointError("model_path is not set")
    check_writable_folder(cfg.output_dir, "output_dir")  # before any computation
    kind, model, processor, train_cfg = load_model(cfg.model_path)
    if kind == "pretraining" and cfg.save_predictions:
        raise ConfigError("save_predictions needs an action-prediction model (the output of `liam train`)")
    classes = tuple(
        cfg.map_object_classes
        if cfg.map_object_classes is not None
        else train_cfg.get("map_object_classes", [])
    )
    out = Path(cfg.output_dir)
    results: dict[str, Any] = {}
    split_rows = {split: _checked_rows(cfg, split, kind, model.config) for split in cfg.splits}
    baselines = None
    if kind == "action":
        train_rows = load_rows(
            cfg.data_source, cfg.train_split, annotations="all", max_episodes=cfg.max_train_episodes
        )
        train_actions = [a for a in train_rows["actions"] if a]
        if not train_actions:
            raise ValueError(
                f"{cfg.data_source} split {cfg.train_split!r} has no actions to fit baselines on"
            )
        baselines = fit_baselines(train_actions, cfg.baseline_orders)
    for split, rows in split_rows.items():
        if kind == "pretraining":
            results[split] = {
                "matching": matching_accuracies(
                    model,
                    processor,
                    rows,
                    pairs_per_batch=cfg.pairs_per_batch,
                    episodes_per_batch=cfg.episodes_per_batch,
                    max_frames=cfg.matching_max_frames,
                    seed=cfg.seed,
                    mixed_precision=cfg.mixed_precision,
                )
            }
            continue
        records: list[dict[str, Any]] | None = [] if cfg.save_predictions else None
        y_true, y_pred = teacher_forced_predictions(
            model,
            processor,
            rows,
            batch_size=cfg.batch_size,
            map_object_classes=classes,
            max_frames=cfg.max_frames,
            mixed_precision=cfg.mixed_precision,
            progress_bar=cfg.progress_bar,
            records=records,
            features=text_features_for(model, processor, rows),
        )
        m = action_metrics(y_true, y_pred)
        m.update(_model_change_accuracies(y_true, y_pred, list(rows["actions"]), cfg.max_frames))
        if records is not None:
            m["predictions_file"] = _save_predictions(cfg, split, records, classes)
        m["baselines"] = baseline_metrics(baselines, list(rows["actions"]), cfg.max_frames)
        m["num_episodes"] = len(rows)
        if cfg.confusion_matrix:
            png = save_confusion_matrix(
                confusion_matrix(y_true, y_pred),
                out / f"confusion_{split}.png",
                title=f"{split}: confusion matrix (row-normalised)",
            )
            m["confusion_matrix_png"] = png.name
        results[split] = m
    write_results(results, out)
    return results


def _predict_rows(
    agent: Any, rows: Any, classes: tuple[str, ...], cfg: PredictConfig, split: str
) -> dict[str, list[tuple[str, str]]]:
    """{key: [(action, object), ...]} of each row, the agent's own actions fed back (see `predict`)."""
    from liam_hf.data.frames import decode_frame
    from liam_hf.data.instructions import instruction_of
    from liam_hf.data.maps import semantic_maps
    from liam_hf.processing.processing_liam import STOP_ACTION

    config = agent.model.config
    out: dict[str, list[tuple[str, str]]] = {}
    bar = tqdm_disable(cfg.progress_bar)
    for i in tqdm(range(len(rows)), desc=f"predict {split}", unit="episode", disable=bar):
        row = rows[i]
        frames = row["frames"]
        if config.use_images and not frames:
            raise ValueError(
                f"episode {row['task_id']} has no frames but the model uses images "
                "(train with model.use_images=false for data without pixels)"
            )
        agent.reset(instruction_of(row))
        done: list[tuple[str, str]] = []
        for t in range(cfg.max_steps):
            frame = decode_frame(frames[min(t, len(frames) - 1)]) if config.use_images else None
            smap = None
            if config.use_map:
                actions = [a for a, _ in done]
                smap = semantic_maps(row, object_classes=classes, actions=actions + [STOP_ACTION])[t]
            step = agent.act(frame, semantic_map=smap)
            done.append((step.action, step.object))
            if step.action == STOP_ACTION:
                break
        key = row["task_id"] if cfg.annotations == "first" else f"{row['task_id']}:{row['annotation_index']}"
        out[key] = done
    return out


def predict(cfg: PredictConfig) -> dict[str, list[str]]:
    """Roll LiamAgent out on each episode (its own actions fed back).

    Writes {task_id: [actions]} as JSON, and with `leaderboard_output` ALFRED's leaderboard JSON of tests_seen
    and tests_unseen.

    There is no simulator here: the frame of step t is the episode's recorded frame t where one exists (the
    last one after that), and the semantic map of step t is dead-reckoned from the predicted actions.
    """
    from liam_hf.agent import LiamAgent
    from liam_hf.evaluation.leaderboard import LEADERBOARD_SPLITS, write_leaderboard

    if not cfg.model_path:
        raise CheckpointError("model_path is not set")
    if Path(cfg.output).is_dir():
        raise ConfigError(f"output {cfg.output} is a folder; expected a JSON file name")
    check_writable_folder(Path(cfg.output).parent, "output")
    kind, model, processor, train_cfg = load_model(cfg.model_path)
    if kind != "action":
        raise CheckpointError(
            f"{cfg.model_path} is a pre-training model; `liam predict` needs a trained "
            "LiamForActionPrediction (the output of `liam train`)"
        )
    classes = tuple(
        cfg.map_object_classes
        if cfg.map_object_classes is not None
        else train_cfg.get("map_object_classes", [])
    )
    splits = [cfg.split] + (
        [s for s in LEADERBOARD_SPLITS if s != cfg.split] if cfg.leaderboard_output else []
    )
    rows = {}
    for split in splits:  # every split is read (and refused if empty) before any episode runs
        rows[split] = load_rows(
            cfg.data_source, split, annotations=cfg.annotations, max_episodes=cfg.max_episodes
        )
        if len(rows[split]) == 0:
            raise ValueError(f"{cfg.data_source} split {split!r} is empty")
    agent = LiamAgent(model, processor)
    predicted = {s: _predict_rows(agent, r, classes, cfg, s) for s, r in rows.items()}
    out = {key: [a for a, _ in steps] for key, steps in predicted[cfg.split].items()}
    path = Path(cfg.output)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=1) + "\n", encoding="utf-8")
    if cfg.leaderboard_output:
        write_leaderboard({s: predicted[s] for s in LEADERBOARD_SPLITS}, cfg.leaderboard_output)
    return out


__all__ = [
    "baseline_metrics",
    "evaluate",
    "fit_baselines",
    "load_model",
    "matching_accuracies",
    "predict",
    "results_table",
    "teacher_forced_predictions",
]
