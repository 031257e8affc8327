"""ALFRED -> Parquet shards with declared features, a dataset card, and streaming helpers.

The format is that of docs/design.md 4.3. Layout of a build (what ``load_alfred(out, split)`` and
``datasets.load_dataset(out)`` read)::

    out/README.md                               dataset card; YAML ``configs`` name the splits' files
    out/build_report.json                       rows / trials / shards per split, skipped trials
    out/data/<split>-00000-of-0000N.parquet     shard files, features in the schema metadata

Shards hold contiguous runs of trials in the reader's order, so reading the shards one after another gives
the rows of ``load_alfred(raw, split)`` in the same order. Shard counts default to 8 per split (fewer only
when a split has fewer trials): a multiple of 1, 2, 4 and 8, so ``split_dataset_by_node`` hands every node
whole shards for up to 8 nodes, or nodes x DataLoader workers up to 8. Pick ``num_shards`` as a multiple of
``world_size * num_workers`` for other set-ups.

A build is written to a temporary sibling folder and renamed into place only when every split succeeded,
so a failed build leaves nothing that looks complete. Splits are never held in memory: rows are encoded and
written in row groups of at most ``rows_per_group`` rows (or ``bytes_per_group`` of frames) with pyarrow.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import time
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import datasets
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from tqdm.auto import tqdm

from liam_hf.data.alfred import (
    FEATURES,
    SPLITS,
    AlfredFormatError,
    SkipReport,
    default_layouts_dir,
    iter_raw_rows,
    list_trials,
    resolve_raw_root,
)
from liam_hf.data.atomic import atomic_directory
from liam_hf.data.shards import shard_name

logger = logging.getLogger(__name__)

DEFAULT_NUM_SHARDS = 8


class ShardWriter:
    """Writes encoded rows to one Parquet file in bounded row groups (memory stays flat).

    Frames are stored as their bytes (never as a path for ``datasets`` to re-read: it drops the bytes of a
    frame whose bare file name exists in the working directory); ``digests`` keeps each row's frame hashes
    so that ``verify_shard`` can check what was written.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        features: datasets.Features = FEATURES,
        *,
        rows_per_group: int = 256,
        bytes_per_group: int = 64 << 20,
    ) -> None:
        self.path = Path(path)
        self.features = features
        self.schema = features.arrow_schema
        self.rows_per_group = rows_per_group
        self.bytes_per_group = bytes_per_group
        self._writer = pq.ParquetWriter(str(self.path), self.schema, compression="zstd")
        self._buffer: list[dict[str, Any]] = []
        self._buffer_bytes = 0
        self.num_rows = 0
        self.digests: list[list[bytes]] = []  # sha256 of each written row's frames, in order

    def write(self, row: dict[str, Any]) -> None:
        """Encode `row` (frames as stored bytes) into the current row group, flushed when it is full."""
        encoded = self.features.encode_example({**row, "frames": []})
        encoded["frames"] = [_frame_cell(f, self.path) for f in row["frames"]]
        self.digests.append([hashlib.sha256(f["bytes"]).digest() for f in encoded["frames"]])
        self._buffer.append(encoded)
        self._buffer_bytes += sum(len(f["bytes"]) for f in encoded["frames"])
        if len(self._buffer) >= self.rows_per_group or self._buffer_bytes >= self.bytes_per_group:
            self.flush()

    def flush(self) -> None:
        """Write the buffered rows as one row group."""
        if self._buffer:
            table = pa.Table.from_pylist(self._buffer, schema=self.schema)
            self._writer.write_table(table, row_group_size=len(self._buffer))
            self.num_rows += len(self._buffer)
            self._buffer, self._buffer_bytes = [], 0

    def close(self) -> None:
        """Flush the buffered rows and close the Parquet file."""
        self.flush()
        self._writer.close()

    def __enter__(self) -> ShardWriter:  # noqa: PYI034
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _frame_cell(frame: Any, shard: Path) -> dict[str, Any]:
    """A frame as a shard stores it: ``{"bytes", "path"}`` with the bytes present (path = bare file name)."""
    if not isinstance(frame, Mapping) or not isinstance(frame.get("bytes"), bytes):
        raise TypeError(
            f"{shard}: frames are stored as bytes; expected {{'bytes': <image bytes>, 'path': <name>}}, got "
            f"{type(frame).__name__}"
        )
    return {"bytes": frame["bytes"], "path": frame.get("path")}


def verify_shard(path: str | os.PathLike, digests: Sequence[Sequence[bytes]]) -> int:
    """Re-read a written shard: every row's frames have bytes equal (sha256) to the source frames written.

    Returns the number of frames; a frame without bytes or with other bytes is an AlfredFormatError naming
    the shard, the row, its trial and the frame.
    """
    pf = pq.ParquetFile(path)
    row = frames = 0
    for g in range(pf.num_row_groups):
        table = pf.read_row_group(g, columns=["trial", "frames"])
        for trial, cells in zip(
            table.column("trial").to_pylist(), table.column("frames").to_pylist(), strict=True
        ):
            got = [
                hashlib.sha256(c["bytes"]).digest() if c and c["bytes"] is not None else None for c in cells
            ]
            want = list(digests[row]) if row < len(digests) else []
            if got != want:
                # the first differing frame; lists of other lengths differ at the end of the shorter
                pairs = enumerate(zip(got, want, strict=False))
                k = next((k for k, (a, b) in pairs if a != b), min(len(got), len(want)))
                what = "has no bytes" if k < len(got) and got[k] is None else "differs from the source frame"
                raise AlfredFormatError(
                    path,
                    "frames",
                    f"row {row} ({trial}) frame {k} read back {what} ({len(got)} of {len(want)} frames)",
                )
            row, frames = row + 1, frames + len(cells)
    if row != len(digests):
        raise AlfredFormatError(path, "<parquet>", f"{row} rows read back, {len(digests)} written")
    return frames


def write_shards(
    rows_per_shard: Iterable[Iterable[dict[str, Any]]],
    out_dir: str | os.PathLike,
    split: str,
    count: int,
    features: datasets.Features = FEATURES,
) -> tuple[list[int], int]:
    """Write ``count`` shards of ``split`` into ``out_dir``, each verified by reading it back.

    ``rows_per_shard`` holds one row iterable per shard; returns (rows per shard, frames in all).
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    sizes, frames = [], 0
    shards = tqdm(enumerate(rows_per_shard), total=count, desc=f"{split} shards", unit="shard", disable=None)
    for index, rows in shards:
        path = out_dir / shard_name(split, index, count)
        with ShardWriter(path, features) as writer:
            for row in rows:
                writer.write(row)
        frames += verify_shard(path, writer.digests)
        sizes.append(writer.num_rows)
    if len(sizes) != count:
        raise RuntimeError(f"wrote {len(sizes)} shards of {split!r}, expected {count}")
    return sizes, frames


def _relative(file: Any, root: Path) -> Any:
    """`file` relative to `root` where it lies inside it.

    The build report is published, local paths are not.
    """
    try:
        return Path(file).resolve().relative_to(root.resolve()).as_posix()
    except (TypeError, ValueError):
        return file if file is None else Path(str(file)).name


def _published(entry: dict[str, str], raw: Path, split: str) -> dict[str, str]:
    """A skipped-trial entry for the (published) build report: paths relative to the source folder."""
    reason = entry["reason"]
    for prefix in {str(raw), str(raw.resolve())}:
        reason = reason.replace(prefix + os.sep, "")
    trial, file = _relative(entry["trial"], raw), _relative(entry.get("file"), raw)
    return dict(entry, split=split, trial=trial, file=file, reason=reason)


def dataset_card(splits: dict[str, dict[str, Any]], *, source: str, skipped: int) -> str:
    """README.md with YAML configs so ``load_dataset(folder_or_repo)`` finds every split's shards.

    ``source`` is the name of the folder the rows came from, never its local path: the card is published by
    ``--push-to-hub``.
    """
    config = "\n".join(f"  - split: {s}\n    path: data/{s}-*.parquet" for s in splits)
    table = "\n".join(
        f"| {s} | {i['trials']:,} | {i['rows']:,} | {i['shards']} | {i['frames']:,} |"
        for s, i in splits.items()
    )
    return f"""---
license: mit
pretty_name: ALFRED for LIAM (json_2.1.0 rows)
task_categories:
- robotics
tags:
- alfred
- embodied-ai
- liam
configs:
- config_name: default
  data_files:
{config}
---

# ALFRED for LIAM

ALFRED (Shridhar et al., CVPR 2020, MIT License) trajectories converted by liam-hf's
`datasets_scripts/build_alfred.py` from `{source}`: one row per language annotation, features declared in
the Parquet schema (load with `liam_hf.data.load_alfred(<this folder or repo>, split)` or
`datasets.load_dataset`).

| split | trials | rows | shards | frames |
|---|---:|---:|---:|---:|
{table}

Trials skipped as invalid: {skipped} (see `build_report.json`).

## Columns

- `task_id`, `trial` (`<task>/<trial>` under the split folder), `split`, `annotation_index`, `task_type`, \
`floor_plan`
- `goal` (task_desc), `instructions` (high_descs), both stripped
- `actions`: the discrete actions as `ClassLabel` ids, ending with `<<stop>>` (empty for the test splits); the
  names are `features["actions"].feature.names` (`int2str` / `str2int`), and the ids are a LIAM model's
  action ids
- `objects`: the object class of each step (receptacle first, class before the first `|`), null where none
- `high_idx`: the subgoal of each step
- `frames`: the first image of each low action plus the last image (E.T.), empty where no pixels exist
- `start_pose` {{x, z, rotation, horizon}}, `object_positions` {{class, x, z}} (scene objects and openable
  receptacles), `reachable_positions` {{x, z}} (the layout): the geometry `liam_hf.data.semantic_maps` \
rasterises.

## Shards

Shards hold contiguous runs of trials in sorted path order; reading them in order gives the raw reader's rows.
Per split the shard count is a multiple of the nodes x workers it is meant for (default 8), so
`datasets.distributed.split_dataset_by_node` gives every node whole shards.
"""


def build_alfred_parquet(
    alfred_root: str | os.PathLike,
    out: str | os.PathLike,
    splits: Sequence[str] = ("train", "valid_seen", "valid_unseen"),
    *,
    num_shards: int = DEFAULT_NUM_SHARDS,
    layouts_dir: str | os.PathLike | None = None,
    skip_invalid: bool = False,
    annotations: str = "all",
    overwrite: bool = False,
    push_to_hub: str | None = None,
    private: bool = False,
) -> dict[str, Any]:
    """Convert raw ALFRED splits to Parquet shards in ``out`` (atomically); returns the build report."""
    raw = resolve_raw_root(alfred_root)
    if raw is None:
        raise FileNotFoundError(
            f"{alfred_root}: no json_2.1.0 folder (expected <root>/json_2.1.0/<split>/...)"
        )
    out = Path(out)
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} exists; pass overwrite=True (--overwrite) to replace it")
    if num_shards < 1:
        raise ValueError(f"num_shards must be >= 1, got {num_shards}")
    layouts = Path(layouts_dir) if layouts_dir else default_layouts_dir(raw)
    report: dict[str, Any] = {"source": raw.name, "splits": {}, "skipped": [], "unknown_objects": {}}
    start = time.time()
    with atomic_directory(out) as tmp:
        for split in splits:
            if split not in SPLITS:
                raise ValueError(f"unknown split {split!r}; expected some of {list(SPLITS)}")
            trials = [str(t) for t in list_trials(raw, split)]
            count = max(1, min(num_shards, len(trials)))
            if count != num_shards:
                logger.warning(
                    "%s: %d trials, so %d shards instead of %d", split, len(trials), count, num_shards
                )
            chunks = [c.tolist() for c in np.array_split(np.array(trials, dtype=object), count)]
            skip = SkipReport()

            def shard_rows(chunk: list[str], skip: SkipReport = skip, split: str = split) -> Iterable[dict]:
                return iter_raw_rows(
                    chunk,
                    split,
                    str(layouts),
                    str(raw / split),
                    annotations=annotations,
                    skip_invalid=skip_invalid,
                    report=skip,
                    embed_frames=True,
                )

            sizes, frames = write_shards((shard_rows(c) for c in chunks), tmp / "data", split, count)
            report["splits"][split] = {
                "trials": len(trials),
                "rows": sum(sizes),
                "shards": count,
                "rows_per_shard": sizes,
                "frames": frames,
            }
            report["skipped"] += [_published(e, raw, split) for e in skip.skipped]
            for k, v in skip.unknown_objects.items():
                report["unknown_objects"][k] = report["unknown_objects"].get(k, 0) + v
            logger.info("%s: %d rows in %d shards", split, sum(sizes), count)
        report["seconds"] = round(time.time() - start, 2)
        (tmp / "build_report.json").write_text(json.dumps(report, indent=2), encoding="utf-8")
        (tmp / "README.md").write_text(
            dataset_card(report["splits"], source=raw.name, skipped=len(report["skipped"])), encoding="utf-8"
        )
    if push_to_hub:
        push_folder_to_hub(out, push_to_hub, private=private)
    return report


def push_folder_to_hub(
    folder: str | os.PathLike, repo_id: str, *, private: bool = False, token: str | None = None
) -> str:
    """Upload a build (shards + card) to a Hub dataset repo; returns the commit URL."""
    from huggingface_hub import HfApi

    api = HfApi(token=token)
    api.create_repo(repo_id, repo_type="dataset", private=private, exist_ok=True)
    info = api.upload_folder(
        folder_path=str(folder),
        repo_id=repo_id,
        repo_type="dataset",
        commit_message="Upload ALFRED rows built by liam-hf build_alfred.py",
    )
    return str(getattr(info, "commit_url", info))


# --- streaming helpers ---------------------------------------------------------------------------------


def split_by_node(dataset: datasets.IterableDataset, rank: int, world_size: int) -> datasets.IterableDataset:
    """``split_dataset_by_node`` that insists on whole shards per node (every row once, no skipping)."""
    from datasets.distributed import split_dataset_by_node

    shards = getattr(dataset, "num_shards", None) or getattr(dataset, "n_shards", 1)
    if shards % world_size:
        raise ValueError(
            f"{shards} shards do not divide evenly over {world_size} nodes; rebuild with --num-shards a "
            f"multiple of {world_size} (or use datasets.distributed.split_dataset_by_node, which then skips "
            "examples)"
        )
    return split_dataset_by_node(dataset, rank=rank, world_size=world_size)
