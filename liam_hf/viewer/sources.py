"""Where the viewer's episodes come from: a dataset split, and the saved predictions of `liam evaluate`.

Episodes are always built from the dataset's rows (maps, poses and frames come from the data); predictions
are attached to the rows they were made on, matched by split, trial and annotation index, and checked
against the row's true actions so predictions from another data source are refused, not shown wrongly.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from liam_hf.data.alfred import load_alfred
from liam_hf.data.rows import with_action_names
from liam_hf.evaluation.predictions import PredictionsFormatError, read_predictions
from liam_hf.viewer.episode import Prediction, ViewEpisode, episode_from_row


def _named_rows(data_source: str, split: str, annotations: str) -> Any:
    """Read the rows of one split with frames decoded and actions as names (episodes are drawn from them)."""
    return with_action_names(load_alfred(data_source, split, annotations=annotations))


def iter_rows(
    data_source: str, split: str, *, annotations: str = "all", max_episodes: int | None = None
) -> Iterator[dict]:
    """The rows of one split (frames decoded), at most `max_episodes`."""
    if not data_source:
        raise ValueError("data_source is not set (an ALFRED json_2.1.0 folder, Parquet folder or Hub id)")
    rows = _named_rows(data_source, split, annotations)
    count = len(rows) if max_episodes is None else min(max_episodes, len(rows))
    for i in range(count):
        yield rows[i]


def dataset_episodes(
    data_source: str,
    splits: Sequence[str],
    *,
    max_episodes: int | None = None,
    annotations: str = "all",
    object_classes: Sequence[str] = (),
) -> list[ViewEpisode]:
    """Episodes of each split (at most `max_episodes` per split), true actions only."""
    return [
        episode_from_row(row, object_classes)
        for split in splits
        for row in iter_rows(data_source, split, annotations=annotations, max_episodes=max_episodes)
    ]


def prediction_of(record: dict[str, Any]) -> Prediction:
    """The `Prediction` of one episode record of a predictions file."""
    return Prediction(
        actions=list(record["actions"]),
        objects=list(record["objects"]),
        action_top3=record["action_top3"],
        object_top3=record["object_top3"],
        progress=[float(p) for p in record["progress"]],
    )


def _check_matches(file: Path, record: dict[str, Any], ep: ViewEpisode) -> None:
    n = len(record["actions"])
    if n > ep.num_steps or list(record["true_actions"]) != ep.actions[:n]:
        raise PredictionsFormatError(
            file,
            f"episodes[trial={record['trial']!r}].true_actions",
            f"differ from the actions of that episode in the data source ({ep.num_steps} steps); were these "
            "predictions made on another data source?",
        )


def prediction_episodes(
    path: str | os.PathLike,
    data_source: str | None = None,
    *,
    max_episodes: int | None = None,
    object_classes: Sequence[str] | None = None,
) -> list[ViewEpisode]:
    """Episodes of a predictions file (at most `max_episodes`), each with its predictions attached.

    The rows are read from `data_source`, else from the data source the file names; object map channels
    default to those the model was evaluated with.
    """
    path = Path(path)
    doc = read_predictions(path)
    source = data_source or doc.get("data_source")
    if not source:
        raise PredictionsFormatError(path, "data_source", "not set here; pass --data_source")
    records = doc["episodes"][:max_episodes] if max_episodes is not None else doc["episodes"]
    wanted = {(r["trial"], int(r["annotation_index"])): r for r in records}
    classes = tuple(doc.get("map_object_classes") or ()) if object_classes is None else tuple(object_classes)
    rows = _named_rows(source, doc["split"], doc.get("annotations", "all"))
    keys = zip(rows["trial"], rows["annotation_index"], strict=True)
    index = {(t, int(a)): i for i, (t, a) in enumerate(keys)}
    missing = [k for k in wanted if k not in index]
    if missing:
        raise PredictionsFormatError(
            path,
            "episodes",
            f"{len(missing)} episodes are not in {source} split {doc['split']!r}, e.g. {missing[0]}",
        )
    episodes = []
    for key, record in wanted.items():
        ep = episode_from_row(rows[index[key]], classes)
        _check_matches(path, record, ep)
        ep.prediction = prediction_of(record)
        episodes.append(ep)
    return episodes


#: What stands in for a failed action when poses are dead-reckoned: the agent did not move or turn.
_NO_MOTION = "<<stop>>"


def rollout_episode(
    row: dict[str, Any], record: dict[str, Any], object_classes: Sequence[str]
) -> ViewEpisode:
    """A `ViewEpisode` of one closed-loop episode: the agent's actions, maps and poses from them."""
    failures = {int(f["step"]): str(f.get("reason", "failed")) for f in record.get("failures", [])}
    actions = list(record["actions"])
    if not actions:
        raise ValueError(f"rollout of {record['trial_id']} ({record.get('policy')}) has no actions")
    moved = [_NO_MOTION if t in failures else a for t, a in enumerate(actions)]
    agent_row = {**row, "actions": moved, "frames": [], "high_idx": [-1] * len(actions)}
    ep = episode_from_row(agent_row, object_classes)
    ep.actions, ep.objects = actions, list(record.get("objects") or [None] * len(actions))
    ep.key = f"{ep.key}__{record.get('policy', 'policy')}".replace("/", "_")
    ep.failures, ep.source = failures, "rollout"
    met, total = record.get("goal_conditions_met", 0), record.get("goal_conditions_total", 0)
    ep.extra = {
        "policy": record.get("policy", "?"),
        "success": "yes" if record.get("success") else "no",
        "goal conditions": f"{met} / {total}",
        "failed actions": len(failures),
        "end": record.get("end", "?"),
        "expert steps": record.get("expert_length", "?"),
    }
    return ep


def rollout_episodes(
    path: str | os.PathLike,
    data_source: str,
    *,
    max_episodes: int | None = None,
    object_classes: Sequence[str] = (),
) -> list[ViewEpisode]:
    """Episodes of a `liam rollout` rollouts.json (at most `max_episodes` per split and policy).

    The instruction, start pose and layout come from the trial's row in `data_source` (its first
    annotation); the file stores no frames, so the pages say "no frame".
    """
    from liam_hf.evaluation.rollout import ROLLOUTS_FORMAT

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"rollouts file not found: {path}")
    doc = json.loads(path.read_text(encoding="utf-8"))
    if not isinstance(doc, dict) or doc.get("format") != ROLLOUTS_FORMAT:
        raise PredictionsFormatError(path, "format", f"expected {ROLLOUTS_FORMAT!r} (a `liam rollout` file)")
    if not data_source:
        data_source = (doc.get("settings") or {}).get("data_source")
    episodes = []
    for split, by_policy in doc.get("results", {}).items():
        rows = _named_rows(data_source, split, "first")
        index = {t: i for i, t in enumerate(rows["trial"])}
        for entry in by_policy.values():
            for record in entry["episodes"][:max_episodes]:
                if record["trial_id"] not in index:
                    raise PredictionsFormatError(
                        path, "trial_id", f"{record['trial_id']!r} is not in {data_source} split {split!r}"
                    )
                episodes.append(rollout_episode(rows[index[record["trial_id"]]], record, object_classes))
    return episodes
