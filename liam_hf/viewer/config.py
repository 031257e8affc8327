"""`liam view`'s configuration."""

# ruff: noqa: RUF009  (`_help` is dataclasses.field with a help text; ruff cannot see that)
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from liam_hf.config_files import ConfigError
from liam_hf.config_files import config_field as _help


@dataclass
class ViewConfig:
    """`liam view`: self-contained HTML pages per episode (and an index).

    Of a dataset split, of the saved predictions of `liam evaluate --save_predictions`, or of the rollouts of
    `liam rollout`.
    """

    data_source: str | None = _help(
        "ALFRED json_2.1.0 folder, Parquet folder or Hub dataset id (for predictions / rollouts: the "
        "one they name, unless given)",
        default=None,
    )
    splits: list[str] = _help(
        "splits to view (without --predictions / --rollouts)", default_factory=lambda: ["valid_seen"]
    )
    max_episodes: int | None = _help(
        "at most this many episodes per split / predictions file / policy", default=10
    )
    annotations: Literal["all", "first"] = _help("rows per trial of a dataset split", default="first")
    predictions: list[str] = _help(
        "predictions_<split>.json files written by `liam evaluate --save_predictions`", default_factory=list
    )
    rollouts: str | None = _help("rollouts.json written by `liam rollout`", default=None)
    output_dir: str = _help("where the pages, index.html and the GIFs go", default="outputs/view")
    gif: bool = _help(
        "also write an animated GIF per episode (and an MP4 where imageio-ffmpeg is installed)", default=False
    )
    map_object_classes: list[str] | None = _help(
        "object map channels (None: as the predictions were made with, else none)", default=None
    )
    frame_size: int = _help("frames are scaled down to at most this many pixels a side", default=300)
    jpeg_quality: int = _help("JPEG quality of the embedded frames (1-95)", default=75)
    fps: float = _help("steps per second when playing (pages and GIFs)", default=4.0)

    def validate(self) -> None:
        """Refuse values that cannot work, before anything is read (called by `load_config`)."""
        checks = [
            (self.max_episodes is None or self.max_episodes >= 1, "max_episodes", "at least 1 (or none)"),
            (16 <= self.frame_size <= 2048, "frame_size", "between 16 and 2048"),
            (1 <= self.jpeg_quality <= 95, "jpeg_quality", "between 1 and 95"),
            (0 < self.fps <= 60, "fps", "in (0, 60]"),
            (
                bool(self.predictions or self.rollouts or self.data_source),
                "data_source",
                "set (or --predictions / --rollouts)",
            ),
        ]
        for ok, name, expected in checks:
            if not ok:
                raise ConfigError(f"view: {name} must be {expected}, got {getattr(self, name)!r}")
