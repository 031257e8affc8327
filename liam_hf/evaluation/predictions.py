"""Per-step predictions of `liam evaluate --save_predictions`: one JSON file per split.

``predictions_<split>.json`` (UTF-8)::

    {
      "format": "liam-predictions", "version": 1,
      "model_path": str, "data_source": str, "split": str, "annotations": "all" | "first",
      "max_frames": int | null, "map_object_classes": [str, ...],
      "episodes": [
        {
          "task_id": str, "trial": str, "annotation_index": int,
          "true_actions": [str] * n, "true_objects": [str | null] * n,
          "actions": [str] * n,            # argmax over the 13 real actions (what the metrics count)
          "objects": [str] * n,            # argmax over the 82 object classes ("NoObject" included)
          "action_top3": [[[str, float] * 3] * n],   # softmax over the 13 real actions, best first
          "object_top3": [[[str, float] * 3] * n],   # softmax over the 82 classes, best first
          "progress": [float] * n          # the goal-progress head, in [0, 1]
        }, ...
      ]
    }

``n`` is the number of steps evaluated (the episode's length, capped at ``max_frames``); step ``t`` is
teacher-forced (the true actions ``0..t-1`` fed in). Probabilities are rounded to 4 decimals.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # torch and the vocabularies are imported where used: the CLI imports this module
    import torch

FORMAT = "liam-predictions"
VERSION = 1
TOP_K = 3
_EPISODE_LISTS = (
    "true_actions",
    "true_objects",
    "actions",
    "objects",
    "action_top3",
    "object_top3",
    "progress",
)


class PredictionsFormatError(ValueError):
    """A predictions file that does not follow the format above; names the file, the field and the problem."""

    def __init__(self, file: str | os.PathLike, field: str, problem: str) -> None:
        super().__init__(f"{file}: field {field!r}: {problem}")


def predictions_path(output_dir: str | os.PathLike, split: str) -> Path:
    """Where `liam evaluate --save_predictions` writes the predictions of `split`."""
    return Path(output_dir) / f"predictions_{split}.json"


def _top_k(probs: torch.Tensor, names: Sequence[str]) -> list[list[list[Any]]]:
    """(n, C) probabilities -> per step the TOP_K [name, probability] pairs, best first."""
    values, idx = probs.topk(min(TOP_K, probs.shape[-1]), dim=-1)
    return [
        [[names[int(i)], round(float(v), 4)] for v, i in zip(vs, ix, strict=True)]
        for vs, ix in zip(values, idx, strict=True)
    ]


def episode_records(
    rows: Sequence[Mapping[str, Any]],
    mask: torch.Tensor,
    action_logits: torch.Tensor,
    object_logits: torch.Tensor,
    progress: torch.Tensor,
) -> list[dict[str, Any]]:
    """One record per row of a batch from the model's outputs.

    mask: (B, T) bool, the steps evaluated; action_logits (B, T, 14); object_logits (B, T, 82);
    progress (B, T).
    """
    from liam_hf.processing.processing_liam import ACTIONS, NUM_REAL_ACTIONS, OBJECTS

    out = []
    for b, row in enumerate(rows):
        keep = mask[b].cpu()
        n = int(keep.sum())
        act_logits = action_logits[b][keep][:, :NUM_REAL_ACTIONS].float().cpu()
        act = act_logits.softmax(-1)
        obj = object_logits[b][keep].float().softmax(-1).cpu()
        out.append(
            {
                "task_id": row["task_id"],
                "trial": row["trial"],
                "annotation_index": int(row["annotation_index"]),
                "true_actions": list(row["actions"][:n]),
                "true_objects": list(row["objects"][:n]),
                "actions": [ACTIONS[int(i)] for i in act_logits.argmax(-1)],  # as the metrics count
                "objects": [OBJECTS[int(i)] for i in obj.argmax(-1)],
                "action_top3": _top_k(act, ACTIONS[:NUM_REAL_ACTIONS]),
                "object_top3": _top_k(obj, OBJECTS),
                "progress": [round(float(p), 4) for p in progress[b][keep].float().cpu()],
            }
        )
    return out


def write_predictions(path: str | os.PathLike, episodes: list[dict[str, Any]], **meta: Any) -> Path:
    """Write a predictions file (``meta``: model_path, data_source, split, annotations, max_frames, ...)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    doc = {"format": FORMAT, "version": VERSION, **meta, "episodes": episodes}
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(doc) + "\n", encoding="utf-8")
    os.replace(tmp, path)  # never a half-written file under the final name
    return path


def _check_episode(file: Path, i: int, ep: Any) -> None:
    from liam_hf.processing.processing_liam import ACTIONS

    where = f"episodes[{i}]"
    if not isinstance(ep, dict):
        raise PredictionsFormatError(file, where, f"expected an object, got {type(ep).__name__}")
    for key in ("task_id", "trial", "annotation_index", *_EPISODE_LISTS):
        if key not in ep:
            raise PredictionsFormatError(file, f"{where}.{key}", "missing")
    n = len(ep["actions"])
    for key in _EPISODE_LISTS:
        if not isinstance(ep[key], list) or len(ep[key]) != n:
            raise PredictionsFormatError(file, f"{where}.{key}", f"expected a list of {n} steps (as actions)")
    bad = [a for a in ep["actions"] + ep["true_actions"] if a not in ACTIONS]
    if bad:
        raise PredictionsFormatError(file, f"{where}.actions", f"unknown action {bad[0]!r}")


def read_predictions(path: str | os.PathLike) -> dict[str, Any]:
    """Read and check a predictions file (the whole structure, before anything uses it)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"predictions file not found: {path}")
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise PredictionsFormatError(path, "<json>", f"not valid JSON: {exc}") from exc
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise PredictionsFormatError(
            path, "format", f"expected {FORMAT!r} (a `liam evaluate --save_predictions` file)"
        )
    if doc.get("version") != VERSION:
        raise PredictionsFormatError(path, "version", f"expected {VERSION}, got {doc.get('version')!r}")
    if not isinstance(doc.get("episodes"), list):
        raise PredictionsFormatError(path, "episodes", "expected a list")
    for i, ep in enumerate(doc["episodes"]):
        _check_episode(path, i, ep)
    return doc
