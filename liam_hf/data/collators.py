"""Batches for the three stages, built from `load_alfred` rows through `LiamProcessor`.

- `EpisodeCollator`: whole episodes (end-to-end training, triple pre-training, evaluation): instruction,
  frames (or cached CLIP features), actions, objects and semantic maps.
- `PairCollator`: image-action pre-training samples, two consecutive frames and the action between them,
  given to the model as episodes of two steps whose first action is the pair's action.

Frames are kept undecoded in the dataset (`Image(decode=False)`) and only the frames a batch needs are
decoded (once per process: `liam_hf.data.frames`), so a pair costs two decodes, not a whole episode.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from liam_hf.data.frames import decode_frame, padded_pixel_values, pixel_values
from liam_hf.data.instructions import instruction_of
from liam_hf.data.labels import action_names
from liam_hf.processing.processing_liam import PAD_ACTION_ID, STOP_ACTION, action_id

#: Keys of a processor batch that the models' forward passes do not take.
NON_MODEL_KEYS = ("lengths",)


def episode_length(row: dict[str, Any], max_frames: int | None = None) -> int:
    """Steps of an episode: its actions, else its frames (capped at `max_frames`)."""
    n = len(row["actions"]) or len(row["frames"])
    return min(n, max_frames) if max_frames else n


class EpisodeCollator:
    """Rows -> model inputs for whole episodes (labels included when the rows have actions)."""

    def __init__(
        self,
        processor: Any,
        *,
        use_images: bool = True,
        use_map: bool = True,
        map_object_classes: Sequence[str] = (),
        max_frames: int | None = None,
        features: Any = None,
        text_features: bool = True,
        with_labels: bool = True,
    ) -> None:
        self.processor = processor
        self.use_images = use_images
        self.use_map = use_map
        self.map_object_classes = tuple(map_object_classes)
        self.max_frames = max_frames
        self.features = features  # FeatureLookup or None
        self.text_features = text_features
        self.with_labels = with_labels

    def maps_of(self, row: dict[str, Any], n: int) -> np.ndarray:
        """Semantic maps of the first `n` steps (docs/design.md 4.2)."""
        from liam_hf.data.maps import semantic_maps

        return np.asarray(semantic_maps(row, object_classes=self.map_object_classes)[:n], dtype=np.float32)

    def __call__(self, rows: list[dict[str, Any]]) -> dict[str, torch.Tensor]:
        """Collate rows into the processor's model inputs, each cut to its first `max_frames` steps."""
        lengths = [episode_length(r, self.max_frames) for r in rows]
        kwargs: dict[str, Any] = {"return_tensors": "pt"}
        if self.features is None or not self.text_features:
            kwargs["instructions"] = [instruction_of(r) for r in rows]
        have_actions = all(len(r["actions"]) for r in rows)
        if have_actions:
            kwargs["actions"] = [action_names(r["actions"][:n]) for r, n in zip(rows, lengths, strict=True)]
            if self.with_labels:
                kwargs["objects"] = [list(r["objects"][:n]) for r, n in zip(rows, lengths, strict=True)]
        use_cached_images = self.features is not None and self.use_images
        pixels = None
        if self.use_images and not use_cached_images:
            frames = [list(r["frames"][:n]) for r, n in zip(rows, lengths, strict=True)]
            if have_actions:  # the actions give the lengths: pixel values from the frame cache
                for i, (f, n) in enumerate(zip(frames, lengths, strict=True)):
                    if len(f) != n:
                        raise ValueError(f"episode {i}: {len(f)} frames for {n} steps")
                pixels = padded_pixel_values(self.processor, frames)
            else:
                kwargs["frames"] = [[decode_frame(f) for f in ep] for ep in frames]
        if self.use_map:
            kwargs["maps"] = [self.maps_of(r, n) for r, n in zip(rows, lengths, strict=True)]
        if not have_actions and "frames" not in kwargs and "maps" not in kwargs:
            raise ValueError("episodes without actions need frames or maps to know their length")
        batch = dict(self.processor(**kwargs))
        if pixels is not None:
            batch["pixel_values"] = pixels
        for key in NON_MODEL_KEYS:
            batch.pop(key, None)
        if not self.with_labels:
            batch.pop("labels", None)
            batch.pop("object_labels", None)
        if self.features is not None:
            batch.update(self.features.batch(rows, lengths, images=self.use_images, text=self.text_features))
            if self.text_features:
                batch.pop("input_ids", None)
        return batch


class PairCollator:
    """(row, t) samples -> episodes of two frames whose first action is a_t (image-action pre-training)."""

    def __init__(self, processor: Any) -> None:
        self.processor = processor

    def __call__(self, samples: list[tuple[dict[str, Any], int]]) -> dict[str, torch.Tensor]:
        """Collate (row, t) samples into the frame pairs (t, t + 1) and the action taken between them."""
        frames = [f for r, t in samples for f in (r["frames"][t], r["frames"][t + 1])]
        pixels = pixel_values(self.processor, frames)
        pixels = pixels.reshape(len(samples), 2, *pixels.shape[1:])
        actions = torch.tensor(
            [
                [
                    action_id(action_names(r["actions"][t : t + 1])[0], f"{r.get('task_id', '?')} step {t}"),
                    PAD_ACTION_ID,
                ]
                for r, t in samples
            ],
            dtype=torch.long,
        )
        return {
            "pixel_values": pixels,
            "action_ids": actions,
            "step_mask": torch.ones(len(samples), 2, dtype=torch.long),
        }


def pair_index(rows: Any, max_frames: int | None = None) -> list[tuple[int, int]]:
    """(row, t) for every consecutive frame pair with a real action between them (stop and pad excluded)."""
    out = []
    for i, (actions, nframes) in enumerate(zip(rows["actions"], rows["num_frames"], strict=True)):
        n = min(len(actions), nframes)
        if max_frames:
            n = min(n, max_frames)
        names = action_names(actions[: n - 1])
        for t in range(n - 1):
            if names[t] != STOP_ACTION:
                out.append((i, t))
    return out
