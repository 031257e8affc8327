"""Per-step action metrics (docs/design.md 5.3): accuracy, macro-F1 over the real classes, per-class P/R/F1.

Inputs are flat sequences of action ids of the steps that count (padding already removed). Macro-F1 is the
mean per-class F1 over the 13 real classes (12 actions and `<<stop>>`) that occur in the ground truth or in
the predictions; a class absent from both is left out rather than counted as 0 or 1.

Accuracy is also split at the expert's changes of action (`change_accuracies`): a step whose true action
differs from the episode's previous one, or its first step, is a change; every other step continues what the
expert was doing. Copying the previous action is right on every continuation and wrong at every change, and a
policy run in closed loop must get the changes right (where to turn, when to stop walking, when to pick up).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from liam_hf.processing.processing_liam import ACTIONS, NUM_REAL_ACTIONS, PAD_ACTION_ID

REAL_ACTIONS: tuple[str, ...] = ACTIONS[:NUM_REAL_ACTIONS]


def _as_ids(values: Sequence[int] | np.ndarray, what: str) -> np.ndarray:
    arr = np.asarray(values, dtype=np.int64).reshape(-1)
    bad = arr[(arr < 0) | (arr >= NUM_REAL_ACTIONS)]
    if bad.size:
        raise ValueError(
            f"{what} contains ids outside the 13 real actions (pad is {PAD_ACTION_ID}): "
            f"{sorted(set(bad.tolist()))[:10]}"
        )
    return arr


def confusion_matrix(y_true: Sequence[int], y_pred: Sequence[int]) -> np.ndarray:
    """13 x 13 counts, rows = truth, columns = prediction."""
    t, p = _as_ids(y_true, "y_true"), _as_ids(y_pred, "y_pred")
    if t.shape != p.shape:
        raise ValueError(f"y_true and y_pred differ in length: {t.size} vs {p.size}")
    cm = np.zeros((NUM_REAL_ACTIONS, NUM_REAL_ACTIONS), dtype=np.int64)
    np.add.at(cm, (t, p), 1)
    return cm


def action_metrics(y_true: Sequence[int], y_pred: Sequence[int]) -> dict:
    """accuracy, macro_f1, per_class {name: {precision, recall, f1, support}}, num_steps, classes_averaged."""
    cm = confusion_matrix(y_true, y_pred)
    total = int(cm.sum())
    if total == 0:
        raise ValueError("no steps to score (empty ground truth)")
    tp = np.diag(cm).astype(np.float64)
    support = cm.sum(axis=1).astype(np.float64)
    predicted = cm.sum(axis=0).astype(np.float64)
    precision = np.divide(tp, predicted, out=np.zeros_like(tp), where=predicted > 0)
    recall = np.divide(tp, support, out=np.zeros_like(tp), where=support > 0)
    denom = precision + recall
    f1 = np.divide(2 * precision * recall, denom, out=np.zeros_like(tp), where=denom > 0)
    present = (support > 0) | (predicted > 0)
    per_class = {
        REAL_ACTIONS[i]: {
            "precision": float(precision[i]),
            "recall": float(recall[i]),
            "f1": float(f1[i]),
            "support": int(support[i]),
        }
        for i in range(NUM_REAL_ACTIONS)
        if present[i]
    }
    return {
        "accuracy": float(tp.sum() / total),
        "macro_f1": float(f1[present].mean()),
        "per_class": per_class,
        "num_steps": total,
        "classes_averaged": int(present.sum()),
    }


def change_steps(episodes: Sequence[Sequence[int]]) -> np.ndarray:
    """Bool over the concatenated steps of `episodes` (action ids): True at the expert's changes of action.

    A change is a step whose action differs from the episode's previous one, and every episode's first step
    (there is nothing to continue).
    """
    flags = [np.concatenate([[True], ids[1:] != ids[:-1]]) for ids in map(np.asarray, episodes) if ids.size]
    return np.concatenate(flags) if flags else np.zeros(0, dtype=bool)


def change_accuracies(y_true: Sequence[int], y_pred: Sequence[int], changes: Sequence[bool]) -> dict:
    """Accuracy at the changes of action and at the continuations, with the number of steps of each.

    Keys change_accuracy, continuation_accuracy (None where there is no such step), change_steps and
    continuation_steps; `changes` marks the steps of `y_true` that are changes of action (`change_steps`).
    """
    t, p = _as_ids(y_true, "y_true"), _as_ids(y_pred, "y_pred")
    c = np.asarray(changes, dtype=bool).reshape(-1)
    if not t.shape == p.shape == c.shape:
        raise ValueError(f"y_true, y_pred and changes differ in length: {t.size}, {p.size}, {c.size}")
    right = t == p
    return {
        "change_accuracy": float(right[c].mean()) if c.any() else None,
        "continuation_accuracy": float(right[~c].mean()) if (~c).any() else None,
        "change_steps": int(c.sum()),
        "continuation_steps": int((~c).sum()),
    }


def save_confusion_matrix(cm: np.ndarray, path: str | Path, title: str = "") -> Path:
    """Row-normalised confusion matrix as a PNG (matplotlib, Agg backend: no display needed)."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    rows = cm.sum(axis=1, keepdims=True)
    norm = np.divide(cm, rows, out=np.zeros(cm.shape, dtype=np.float64), where=rows > 0)
    fig, ax = plt.subplots(figsize=(8, 7))
    im = ax.imshow(norm, vmin=0.0, vmax=1.0, cmap="Blues")
    ax.set_xticks(range(len(REAL_ACTIONS)), REAL_ACTIONS, rotation=60, ha="right", fontsize=8)
    ax.set_yticks(range(len(REAL_ACTIONS)), REAL_ACTIONS, fontsize=8)
    ax.set_xlabel("predicted")
    ax.set_ylabel("true")
    for i in range(cm.shape[0]):
        for j in range(cm.shape[1]):
            if cm[i, j]:
                ax.text(
                    j,
                    i,
                    str(int(cm[i, j])),
                    ha="center",
                    va="center",
                    fontsize=6,
                    color="white" if norm[i, j] > 0.5 else "black",
                )
    ax.set_title(title or "confusion matrix (row-normalised, counts shown)")
    fig.colorbar(im, ax=ax, fraction=0.046)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
