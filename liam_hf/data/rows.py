"""Rows of a split as training and evaluation read them: frames left undecoded, counted without decoding."""

from __future__ import annotations

import functools
from typing import Any

import datasets
import pyarrow.compute as pc

from liam_hf.data.alfred import load_alfred
from liam_hf.data.errors import DataError


def load_rows(
    source: str | None,
    split: str,
    *,
    annotations: str = "all",
    streaming: bool = False,
    max_episodes: int | None = None,
) -> Any:
    """`load_alfred` rows with frames left undecoded (decoded per batch), capped at `max_episodes`.

    With `max_episodes`, only that many rows are read (the first ones, as in the whole split's order): the
    split is streamed and cut, never built in full.
    """
    if not source:
        raise DataError(
            "data_source is not set: pass --data_source PATH (an ALFRED json_2.1.0 folder, Parquet shards "
            "or a Hub dataset id owner/name)"
        )
    try:
        rows = load_alfred(
            source, split, streaming=streaming or max_episodes is not None, annotations=annotations
        )
        if max_episodes is not None:
            rows = rows.take(max_episodes)
            if not streaming:
                rows = datasets.Dataset.from_list(list(rows), features=rows.features)
                if len(rows) == 0:
                    raise ValueError("corresponds to no data")
    except ValueError as exc:
        if "corresponds to no data" in str(exc):  # datasets' words for a generator that yields no row
            raise DataError(f"{source} split {split!r} is empty: no episodes") from exc
        raise
    except ConnectionError as exc:  # not a local folder, so read as a Hub dataset id, which is out of reach
        raise DataError(
            f"data_source {source!r} is not a local folder, and as a Hub dataset id it cannot be reached "
            f"({exc}); pass the path of an ALFRED json_2.1.0 folder or Parquet shards"
        ) from exc
    return with_action_names(rows.cast_column("frames", datasets.List(datasets.Image(decode=False))))


def with_action_names(rows: Any) -> Any:
    """Give `load_alfred` rows whose `actions` read as names (the processor, maps and metrics take names).

    The rows store the actions as `ClassLabel` ids, as a `datasets` user expects; this decodes them on
    access (lazily: nothing is rewritten), and leaves rows that already hold names as they are.
    """
    labels = rows.features["actions"].feature
    if not isinstance(labels, datasets.ClassLabel):
        return rows
    named = functools.partial(_named_actions, labels)  # picklable: DataLoader workers may be spawned
    if isinstance(rows, datasets.IterableDataset):
        features = datasets.Features({**rows.features, "actions": datasets.List(datasets.Value("string"))})
        return rows.map(named, batched=True, batch_size=1, features=features)  # batch of 1: frames not held
    return rows.with_transform(named)


def _named_actions(labels: datasets.ClassLabel, batch: dict[str, Any]) -> dict[str, Any]:
    """Replace a batch's action ids by their names under ``labels`` (a batch without actions is kept)."""
    if "actions" in batch:
        batch["actions"] = [labels.int2str(list(ids)) for ids in batch["actions"]]
    return batch


def frame_counts(rows: Any) -> list[int]:
    """Number of frames per row, read from the Arrow column without decoding any image."""
    out: list[int] = []
    for table in rows.select_columns(["frames"]).with_format("arrow").iter(batch_size=256):
        out += pc.list_value_length(table.column("frames")).to_pylist()
    return out


def require_frames(rows: Any, where: str, hint: str) -> None:
    """Refuse rows with fewer frames than actions (data without pixels) for a model that reads frames."""
    counts = frame_counts(rows)
    actions = rows["actions"]
    short = sum(1 for n, a in zip(counts, actions, strict=True) if n < len(a))
    if short:
        raise DataError(f"{where}: {short} of {len(actions)} episodes have fewer frames than actions; {hint}")
