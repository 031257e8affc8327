"""What the viewer shows of one episode: steps, frames, maps, poses, and optional predictions.

A `ViewEpisode` is built from a `load_alfred` row (`episode_from_row`); predictions of
`liam evaluate --save_predictions` are attached to it afterwards (`sources.attach_predictions`).
Poses are in the map's frame (docs/design.md 4.2): the start at the centre, the start heading along +column,
turning right towards +row; rows and columns are in cells of the pooled map.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from PIL import Image

from liam_hf.data.maps import GRID_CELLS, dead_reckon, semantic_maps, world_to_cells

#: Names of the base map channels, FILM's order (docs/design.md 4.2); object channels follow, named by class.
BASE_CHANNELS: tuple[str, ...] = ("obstacles", "explored", "current location", "past locations")
MAP_RESOLUTION = 60


@dataclass
class Prediction:
    """A model's per-step outputs over the first ``len(actions)`` steps of an episode."""

    actions: list[str]
    objects: list[str]
    action_top3: list[list[list[Any]]]  # per step [[name, probability]] * 3, best first
    object_top3: list[list[list[Any]]]
    progress: list[float]


@dataclass
class ViewEpisode:
    """One episode as the viewer draws it (n steps)."""

    key: str  # unique, file-name safe
    task_id: str
    trial: str
    split: str
    annotation_index: int
    task_type: str
    floor_plan: str
    goal: str
    instructions: list[str]
    high_idx: list[int]  # sub-goal of each step (index into instructions), n
    actions: list[str]  # the true (expert) actions, n
    objects: list[str | None]  # n
    frames: list[Image.Image]  # n, or [] where the data has no pixels
    maps: np.ndarray  # (n, C, R, R) float32 in [0, 1]
    channels: list[str]  # C names
    poses: np.ndarray  # (n, 4): row, column (pooled cells), heading (deg, 0 = +column), horizon (deg)
    prediction: Prediction | None = None
    extra: dict[str, Any] = field(default_factory=dict)  # source-specific facts shown in the header
    failures: dict[int, str] = field(default_factory=dict)  # step -> why its action failed (rollouts)
    source: str = "dataset"  # "dataset" (`actions` are the expert's) or "rollout" (an agent's own)

    @property
    def action_label(self) -> str:
        """The label of the episode's actions: the agent's in a rollout, else the true ones."""
        return "agent's action" if self.source == "rollout" else "true action"

    @property
    def num_steps(self) -> int:
        """Number of steps of the episode."""
        return len(self.actions)

    @property
    def accuracy(self) -> float | None:
        """Share of the predicted steps whose action equals the true one (None without predictions)."""
        if self.prediction is None or not self.prediction.actions:
            return None
        pred = self.prediction.actions
        # predictions may stop at a cap (max_frames) before the episode ends: only the predicted steps count
        return sum(p == t for p, t in zip(pred, self.actions, strict=False)) / len(pred)


def episode_key(split: str, trial: str, annotation_index: int) -> str:
    """A file-name safe unique name: split, trial path and annotation index."""
    raw = f"{split}__{trial}__{annotation_index}"
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", raw.replace("/", "__"))


def map_poses(row: Mapping[str, Any], actions: Sequence[str], resolution: int = MAP_RESOLUTION) -> np.ndarray:
    """(n, 4) poses of the steps in map coordinates: row, column (pooled cells), heading, horizon."""
    start = row["start_pose"]
    world = dead_reckon(start, actions)
    rows, cols = world_to_cells(world[:, 0], world[:, 1], start)
    scale = resolution / GRID_CELLS
    heading = (world[:, 2] - float(start["rotation"])) % 360.0
    return np.stack([(rows + 0.5) * scale, (cols + 0.5) * scale, heading, world[:, 3]], axis=1)


def _rgb(frame: Any) -> Image.Image:
    if isinstance(frame, Image.Image):
        return frame.convert("RGB")
    raise TypeError(f"expected decoded frames (PIL images), got {type(frame).__name__}")


def episode_from_row(row: Mapping[str, Any], object_classes: Sequence[str] = ()) -> ViewEpisode:
    """A `ViewEpisode` of a `load_alfred` row (frames decoded) with its maps for the true actions."""
    actions = list(row["actions"])
    where = f"episode {row['trial']} ({row['split']}, annotation {row['annotation_index']})"
    if not actions:
        raise ValueError(
            f"{where} has no actions (a split without a plan?); there is nothing to step through"
        )
    frames = [_rgb(f) for f in row["frames"]]
    if frames and len(frames) != len(actions):
        raise ValueError(f"{where}: {len(frames)} frames for {len(actions)} actions; expected one per action")
    maps = semantic_maps(row, object_classes=object_classes, resolution=MAP_RESOLUTION)
    high_idx = list(row["high_idx"]) or [0] * len(actions)
    return ViewEpisode(
        key=episode_key(row["split"], row["trial"], int(row["annotation_index"])),
        task_id=row["task_id"],
        trial=row["trial"],
        split=row["split"],
        annotation_index=int(row["annotation_index"]),
        task_type=row["task_type"],
        floor_plan=row["floor_plan"],
        goal=row["goal"],
        instructions=list(row["instructions"]),
        high_idx=[int(h) for h in high_idx],
        actions=actions,
        objects=list(row["objects"]),
        frames=frames,
        maps=np.asarray(maps, dtype=np.float32),
        channels=[*BASE_CHANNELS, *object_classes],
        poses=map_poses(row, actions),
    )
