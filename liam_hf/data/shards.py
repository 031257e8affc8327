"""Checks of a split's Parquet shards before any row is read.

The set is complete and alone (names ``<split>-IIIII-of-NNNNN.parquet``), every file is readable Parquet with
the declared columns, and every row's values follow the rules of ``liam_hf.data.checks``, and every frame is
an image (once per shard version).

Row checks run as vectorised pyarrow / numpy passes over the small columns (not over the frames' bytes),
row group by row group, so memory stays bounded whatever the split size.
"""

from __future__ import annotations

import glob
import hashlib
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from liam_hf.data.checks import POSE_LIMITS, POSITION_LIMIT_M, AlfredFormatError, check_image, number_problem
from liam_hf.data.labels import ACTION_NAMES
from liam_hf.processing.processing_liam import OBJECT_TO_ID

_SHARD = re.compile(r"(?P<split>.+)-(?P<index>\d{5})-of-(?P<count>\d{5})\.parquet")
#: Columns the row checks read (everything but the frames' bytes and the texts).
ROW_COLUMNS = (
    "trial",
    "annotation_index",
    "actions",
    "objects",
    "high_idx",
    "start_pose",
    "object_positions",
    "reachable_positions",
)


def shard_name(split: str, index: int, count: int) -> str:
    """``<split>-00003-of-00008.parquet`` (the Hub's convention)."""
    return f"{split}-{index:05d}-of-{count:05d}.parquet"


def split_files(root: Path, split: str) -> list[str]:
    """The Parquet files of ``split`` under ``root``, in name order (first layout that has any)."""
    patterns = [
        f"data/{split}-*.parquet",
        f"{split}/*.parquet",
        f"data/{split}/*.parquet",
        f"{split}-*.parquet",
    ]
    for pattern in patterns:
        files = sorted(glob.glob(os.path.join(glob.escape(str(root)), pattern)))
        if files:
            return files
    return []


def check_shard_set(files: Sequence[str], split: str) -> None:
    """Shards named ``-of-N`` must be exactly ``0..N-1`` of one N, with no other file beside them."""
    names = [Path(f).name for f in files]
    matches = {n: _SHARD.fullmatch(n) for n in names}
    named = [n for n, m in matches.items() if m and m["split"] == split]
    if not named:
        return  # Parquet files of another naming: read as they are
    folder = Path(files[0]).parent
    stray = [n for n in names if n not in named]
    if stray:
        raise AlfredFormatError(
            folder,
            "<shards>",
            f"stray files {stray} beside the shards of {split!r}; a shard set is read alone",
        )
    counts = sorted({int(matches[n]["count"]) for n in named})
    if len(counts) > 1:
        sets = {c: [n for n in named if int(matches[n]["count"]) == c] for c in counts}
        raise AlfredFormatError(folder, "<shards>", f"shards of {len(counts)} different sets mixed: {sets}")
    expected = {shard_name(split, i, counts[0]) for i in range(counts[0])}
    missing, extra = sorted(expected - set(named)), sorted(set(named) - expected)
    if missing or extra:
        raise AlfredFormatError(
            folder,
            "<shards>",
            f"the {counts[0]} shards of {split!r} are incomplete: missing {missing}, extra {extra}",
        )


#: Column types of shards written by earlier builds that are still read (``datasets`` casts them to the
#: declared feature): ``actions`` as names, before they were stored as ``ClassLabel`` ids.
EARLIER_TYPES: dict[str, pa.DataType] = {"actions": pa.list_(pa.string())}


def check_shard_file(path: str | os.PathLike, schema: pa.Schema) -> int:
    """Raise unless ``path`` is a readable Parquet file with ``schema``'s columns; return its row count.

    Each column has the schema's type (or its earlier type in ``EARLIER_TYPES``), and there are no others.
    """
    if os.path.getsize(path) == 0:
        raise AlfredFormatError(
            path, "<parquet>", "empty file (0 bytes); rebuild or download the shard again"
        )
    try:
        pf = pq.ParquetFile(path)
    except (pa.ArrowException, OSError) as exc:
        raise AlfredFormatError(
            path, "<parquet>", f"not a readable Parquet file (truncated?): {exc}"
        ) from None
    got = pf.schema_arrow
    for field in schema:
        if field.name not in got.names:
            raise AlfredFormatError(path, field.name, f"column missing; expected {field.type}")
        found = got.field(field.name).type
        if not (found.equals(field.type) or found.equals(EARLIER_TYPES.get(field.name, field.type))):
            raise AlfredFormatError(path, field.name, f"expected type {field.type}, got {found}")
    extra = [n for n in got.names if n not in schema.names]
    if extra:
        raise AlfredFormatError(path, extra[0], f"unexpected column(s) {extra}; expected {schema.names}")
    return pf.metadata.num_rows


@dataclass(frozen=True)
class BadRow:
    """A row that breaks a rule: where it is and what is wrong (``error`` is ready to raise)."""

    file: str
    row: int
    trial: str
    annotation_index: int
    error: AlfredFormatError


def invalid_rows(files: Sequence[str]) -> list[BadRow]:
    """Every row of ``files`` that breaks a rule (the first problem of each), in file and row order."""
    bad: list[BadRow] = []
    for file in files:
        pf = pq.ParquetFile(file)
        start = 0
        for g in range(pf.num_row_groups):
            table = pf.read_row_group(g, columns=list(ROW_COLUMNS))
            problems: dict[int, tuple[str, str]] = {}
            for field, rows, problem in _row_problems(table):
                for r in rows:
                    problems.setdefault(int(r), (field, problem(int(r))))
            trials = table.column("trial").to_pylist()
            anns = table.column("annotation_index").to_pylist()
            for r in sorted(problems):
                field, problem = problems[r]
                where = f"row {start + r} (trial {trials[r]!r}, annotation {anns[r]})"
                error = AlfredFormatError(file, field, f"{where}: {problem}")
                bad.append(BadRow(str(file), start + r, trials[r], anns[r], error))
            start += table.num_rows
    return bad


def _row_problems(table: pa.Table):
    """(field, bad row indices, row -> problem text) for each rule over one row group."""
    pose = table.column("start_pose").combine_chunks()
    for key, limit in POSE_LIMITS.items():
        values = pose.field(key).to_numpy(zero_copy_only=False).astype(np.float64)
        yield _number_rule(f"start_pose.{key}", values, np.arange(len(values)), limit)
    for column in ("object_positions", "reachable_positions"):
        struct = table.column(column).combine_chunks()
        for axis in ("x", "z"):
            lists = struct.field(axis)
            values = lists.flatten().to_numpy(zero_copy_only=False).astype(np.float64)
            yield _number_rule(f"{column}.{axis}", values, _row_of_values(lists), POSITION_LIMIT_M)
        keys = ("class", "x", "z") if column == "object_positions" else ("x", "z")
        yield _same_lengths(column, [struct.field(k) for k in keys], keys)
    actions = table.column("actions").combine_chunks()
    if pa.types.is_string(actions.type.value_type):  # a shard of an earlier build: names
        yield _vocabulary_rule("actions", actions, set(ACTION_NAMES), "an action name")
    else:
        yield _label_rule("actions", actions, ACTION_NAMES)
    objects = table.column("objects").combine_chunks()
    yield _vocabulary_rule("objects", objects, set(OBJECT_TO_ID), "null or an object class", allow_null=True)
    high_idx = table.column("high_idx").combine_chunks()
    yield _same_lengths("high_idx", [actions, objects, high_idx], ("actions", "objects", "high_idx"))
    yield _high_idx_rule(high_idx)


def _row_of_values(lists: pa.ListArray) -> np.ndarray:
    """For each flattened value of a list array, the row it belongs to."""
    lengths = pc.list_value_length(lists).fill_null(0).to_numpy(zero_copy_only=False)
    return np.repeat(np.arange(len(lengths)), lengths)


def _number_rule(field: str, values: np.ndarray, rows: np.ndarray, limit: float):
    with np.errstate(invalid="ignore"):
        bad = ~np.isfinite(values) | (np.abs(values) > limit)
    first = {}
    for i in np.nonzero(bad)[0][::-1]:
        first[int(rows[i])] = float(values[i])
    return field, sorted(first), lambda r: number_problem(first[r], limit)


def _same_lengths(field: str, arrays: Sequence[pa.ListArray], keys: Sequence[str]):
    lengths = np.stack([pc.list_value_length(a).fill_null(-1).to_numpy(zero_copy_only=False) for a in arrays])
    bad = np.nonzero((lengths != lengths[0]).any(axis=0))[0]

    def problem(r: int) -> str:
        return f"lists of different lengths {dict(zip(keys, lengths[:, r].tolist(), strict=True))}"

    return field, bad, problem


def _vocabulary_rule(
    field: str, lists: pa.ListArray, names: set[str], expected: str, allow_null: bool = False
):
    values = lists.flatten()
    known = pc.is_in(values, value_set=pa.array(sorted(names)))
    known = pc.or_kleene(known, pc.is_null(values)) if allow_null else known.fill_null(False)
    positions = np.nonzero(~known.to_numpy(zero_copy_only=False))[0]
    rows = _row_of_values(lists)[positions]
    first = {}
    for p, r in zip(positions[::-1], rows[::-1], strict=True):
        first[int(r)] = values[int(p)].as_py()
    return field, sorted(first), lambda r: f"{first[r]!r} is not {expected} of the vocabulary"


def _label_rule(field: str, lists: pa.ListArray, names: Sequence[str]):
    """Find the ``ClassLabel`` ids outside ``0 .. len(names) - 1``."""
    values = lists.flatten().to_numpy(zero_copy_only=False).astype(np.float64)  # nulls -> nan
    rows = _row_of_values(lists)
    first = {}
    for i in np.nonzero(~((values >= 0) & (values < len(names))))[0][::-1]:
        first[int(rows[i])] = values[i]
    expected = f"an id of the {len(names)} labels (0 .. {len(names) - 1}: {', '.join(names)})"
    return field, sorted(first), lambda r: f"label {first[r]:g} is not {expected}"


def _high_idx_rule(lists: pa.ListArray):
    values = lists.flatten().to_numpy(zero_copy_only=False).astype(np.float64)  # nulls -> nan
    rows = _row_of_values(lists)
    back = np.zeros(len(values), dtype=bool)
    back[1:] = (values[1:] < values[:-1]) & (rows[1:] == rows[:-1])
    bad = ~np.isfinite(values) | (values < 0) | back
    first = {}
    for i in np.nonzero(bad)[0][::-1]:
        first[int(rows[i])] = values[i]
    return (
        "high_idx",
        sorted(first),
        lambda r: (
            f"high_idx {first[r]:g} is negative, missing or goes back; subgoal indices are >= 0 and never "
            "decrease"
        ),
    )


def frame_problems(files: Sequence[str], stamp_dir: Path) -> list[BadRow]:
    """Rows whose frames are not decodable images or lack bytes, or whose frame count is off.

    Frames are checked with PIL ``verify``; a row has 0 frames or one per action. Each shard is checked once
    per version: a shard found sound leaves a stamp (keyed by its path, size and mtime) in ``stamp_dir``, so
    later loads only ``stat`` it.
    """
    bad: list[BadRow] = []
    for file in files:
        stamp = stamp_dir / _stamp_name(file)
        if stamp.exists():
            continue
        found = _shard_frame_problems(file)
        if not found:
            stamp_dir.mkdir(parents=True, exist_ok=True)
            stamp.touch()
        bad += found
    return bad


def _stamp_name(file: str | os.PathLike) -> str:
    st = os.stat(file)
    key = f"{os.path.realpath(file)}|{st.st_size}|{st.st_mtime_ns}|frames-1"
    return hashlib.sha256(key.encode()).hexdigest()[:32]


def _shard_frame_problems(file: str) -> list[BadRow]:
    pf = pq.ParquetFile(file)
    bad, start, previous = [], 0, None
    for g in range(pf.num_row_groups):
        table = pf.read_row_group(g, columns=["trial", "annotation_index", "actions", "frames"])
        trials = table.column("trial").to_pylist()
        anns = table.column("annotation_index").to_pylist()
        lengths = pc.list_value_length(table.column("actions")).to_pylist()
        for r, cells in enumerate(table.column("frames").to_pylist()):
            problem = None if cells == previous else _frames_problem(cells, lengths[r] or 0, file)
            previous = cells if problem is None else None  # rows of one trial repeat its frames
            if problem:
                where = f"row {start + r} (trial {trials[r]!r}, annotation {anns[r]})"
                error = AlfredFormatError(file, "frames", f"{where}: {problem}")
                bad.append(BadRow(str(file), start + r, trials[r], anns[r], error))
        start += table.num_rows
    return bad


def _frames_problem(cells: list, num_actions: int, file: str) -> str | None:
    if len(cells) not in (0, num_actions):
        return f"{len(cells)} frames for {num_actions} actions; expected none or one per action"
    for k, cell in enumerate(cells):
        if not cell or cell.get("bytes") is None:
            return f"frame {k} has no bytes"
        try:
            check_image(cell["bytes"], cell.get("path") or f"frame {k}", file, "frames", decode=False)
        except AlfredFormatError as exc:
            return f"frame {k}: {exc.problem}"
    return None
