"""ALFRED reader: raw ``json_2.1.0`` folders, Parquet shards or a Hub repo -> ``datasets`` rows.

The formats are those of docs/design.md 4.1, 6. One row per language annotation. Rows are self-contained for
the semantic maps of docs/design.md 4.2: they carry the start pose, the object positions (pickupable objects
from ``scene.object_poses`` and the openable receptacles of the layout) and the reachable floor positions of
the layout, nothing else from the plan than the expert actions (and the objects they act on, the training
targets).

Raw trials are read with generators (``Dataset.from_generator`` / ``IterableDataset.from_generator``)
so memory stays flat whatever the split size.
"""

from __future__ import annotations

import fnmatch
import glob
import hashlib
import json
import logging
import os
import uuid
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal, NamedTuple

import datasets
import numpy as np

from liam_hf.data.checks import (
    POSE_LIMITS,
    POSITION_LIMIT_M,
    AlfredFormatError,
    check_image,
    checked_index,
    checked_number,
    inside,
    plain_file_name,
)
from liam_hf.data.labels import ACTION_NAMES
from liam_hf.data.shards import (
    check_shard_file,
    check_shard_set,
    frame_problems,
    invalid_rows,
    split_files,
)
from liam_hf.processing.processing_liam import (
    API_TO_DISCRETE,
    EXECUTABLE_ACTIONS,
    INTERACTION_ACTIONS,
    NO_OBJECT,
    OBJECT_TO_ID,
    STOP_ACTION,
)

logger = logging.getLogger(__name__)

SPLITS: tuple[str, ...] = ("train", "valid_seen", "valid_unseen", "tests_seen", "tests_unseen")
#: Splits without a plan (leaderboard test splits): rows have empty actions / objects / frames.
PLANLESS_SPLITS: frozenset[str] = frozenset({"tests_seen", "tests_unseen"})
IMAGE_SUFFIXES: tuple[str, ...] = (".jpg", ".jpeg", ".png")

_f32 = datasets.Value("float32")
_str = datasets.Value("string")

#: The labels of ``actions`` (``features["actions"].feature.names`` / ``int2str``): a row's ids are the
#: default model's action ids.
ACTION_LABELS = datasets.ClassLabel(names=list(ACTION_NAMES))

#: Declared row schema (docs/design.md 4.1). ``objects`` holds ``None`` where a step acts on no object.
FEATURES = datasets.Features(
    {
        "task_id": _str,  # traj_data["task_id"], the trial folder name ("trial_T2019...")
        "trial": _str,  # "<task folder>/<trial folder>" relative to the split folder (unique key)
        "split": _str,
        "annotation_index": datasets.Value("int32"),  # index into turk_annotations.anns
        "task_type": _str,  # "" for the test splits
        "floor_plan": _str,  # "FloorPlan301"
        "goal": _str,  # task_desc, stripped
        "instructions": datasets.List(_str),  # high_descs, stripped
        "actions": datasets.List(ACTION_LABELS),  # docs/design.md 6.1; the last is <<stop>>
        "objects": datasets.List(_str),  # one per action: object class (docs/design.md 6.2) or None
        "high_idx": datasets.List(datasets.Value("int32")),  # subgoal index of each action
        "frames": datasets.List(datasets.Image()),  # one per action where pixels exist, else []
        "start_pose": {"x": _f32, "z": _f32, "rotation": _f32, "horizon": _f32},
        "object_positions": {
            "class": datasets.List(_str),
            "x": datasets.List(_f32),
            "z": datasets.List(_f32),
        },
        "reachable_positions": {"x": datasets.List(_f32), "z": datasets.List(_f32)},
    }
)


@dataclass
class SkipReport:
    """What ``skip_invalid`` left out, and why (one entry per skipped trial), plus unknown-object counts."""

    skipped: list[dict[str, str]] = field(default_factory=list)
    unknown_objects: dict[str, int] = field(default_factory=dict)

    def to_json(self) -> str:
        """The report as indented JSON with sorted keys."""
        return json.dumps(asdict(self), indent=2, sort_keys=True)

    @classmethod
    def read(cls, path: str | os.PathLike) -> SkipReport:
        """Aggregate a report file written by ``load_alfred(..., report_path=...)`` (JSON lines)."""
        report = cls()
        for line in Path(path).read_text(encoding="utf-8").splitlines():
            if not line.strip():
                continue
            entry = json.loads(line)
            if entry.pop("kind") == "skipped":
                report.skipped.append(entry)
            else:
                report.unknown_objects[entry["class"]] = (
                    report.unknown_objects.get(entry["class"], 0) + entry["count"]
                )
        return report


def _append_lines(path: str, entries: list[dict[str, Any]]) -> None:
    """Append JSON lines (one write; O_APPEND keeps lines of concurrent DataLoader workers whole)."""
    if entries:
        with open(path, "a", encoding="utf-8") as fh:
            fh.write("".join(json.dumps(e, sort_keys=True) + "\n" for e in entries))


# --- locating trials -----------------------------------------------------------------------------


def _split_dir(json_root: Path, split: str) -> Path:
    path = json_root / split
    if not path.is_dir():
        present = sorted(p.name for p in json_root.iterdir() if p.is_dir()) if json_root.is_dir() else []
        raise FileNotFoundError(f"{path}: no folder for split {split!r}; splits present: {present}")
    return path


def list_trials(json_root: str | os.PathLike, split: str) -> list[Path]:
    """Trial folders (holding ``traj_data.json``) of a split, sorted by their path under the split folder.

    Handles the two-level train/valid layout (``<task>/<trial>``) and the flat tests layout (``<trial>``).
    """
    split_dir = _split_dir(Path(json_root), split)
    files = glob.glob(os.path.join(glob.escape(str(split_dir)), "*", "traj_data.json"))
    files += glob.glob(os.path.join(glob.escape(str(split_dir)), "*", "*", "traj_data.json"))
    return sorted({Path(f).parent for f in files}, key=lambda p: p.relative_to(split_dir).as_posix())


def resolve_raw_root(source: str | os.PathLike) -> Path | None:
    """The ``json_2.1.0`` folder for ``source`` (that folder or its parent), or None if not raw ALFRED."""
    path = Path(source)
    if (path / "json_2.1.0").is_dir():
        return path / "json_2.1.0"
    has_splits = path.is_dir() and any((path / s).is_dir() for s in SPLITS)
    if has_splits and not list(path.glob("*.parquet")) and not list(path.glob("data/*.parquet")):
        return path
    return None


def default_layouts_dir(json_root: Path) -> Path:
    """``layouts`` beside the ``json_2.1.0`` folder (docs/design.md 4.1).

    Also one level up (``original_samples/``).
    """
    for candidate in (json_root.parent / "layouts", json_root.parent.parent / "layouts"):
        if candidate.is_dir():
            return candidate
    return json_root.parent / "layouts"


# --- layouts ---------------------------------------------------------------------------------------


class LayoutStore:
    """Loads and caches ``FloorPlanN-layout.npy`` (reachable positions) and ``-openable.json``.

    One of each per floor plan.
    """

    def __init__(self, layouts_dir: str | os.PathLike) -> None:
        self.dir = Path(layouts_dir)
        self._cache: dict[str, tuple[dict[str, list], dict[str, list]]] = {}

    def get(self, floor_plan: str, trial_file: str) -> tuple[dict[str, list], dict[str, list]]:
        """(reachable {x, z}, openable receptacles {class, x, z}) for a floor plan."""
        if floor_plan in self._cache:
            return self._cache[floor_plan]
        plain_file_name(floor_plan, self.dir, trial_file, "scene.floor_plan")
        layout_file = self.dir / f"{floor_plan}-layout.npy"
        if not layout_file.is_file():
            raise AlfredFormatError(
                trial_file,
                "scene.floor_plan",
                f"no layout {layout_file} for {floor_plan!r}; pass layouts_dir= (the folder of "
                "FloorPlanN-layout.npy files, `layouts/` beside json_2.1.0 by default)",
            )
        inside(layout_file, self.dir, trial_file, "scene.floor_plan")
        reachable = _read_layout(layout_file)
        open_file = self.dir / f"{floor_plan}-openable.json"
        openable = _read_openable(open_file) if open_file.is_file() else {"class": [], "x": [], "z": []}
        self._cache[floor_plan] = (reachable, openable)
        return reachable, openable


def _read_layout(layout_file: Path) -> dict[str, list]:
    """Reachable {x, z} of a ``FloorPlanN-layout.npy``: an (N, 2) array of finite positions in range."""
    try:
        arr = np.load(layout_file, allow_pickle=False)
    except Exception as exc:
        raise AlfredFormatError(layout_file, "<npy>", f"cannot read layout: {exc}") from exc
    if arr.ndim != 2 or arr.shape[1] != 2 or not np.issubdtype(arr.dtype, np.number):
        raise AlfredFormatError(
            layout_file, "<npy>", f"expected an (N, 2) array of [x, z], got {arr.shape} {arr.dtype}"
        )
    bad = np.argwhere(~np.isfinite(arr) | (np.abs(arr) > POSITION_LIMIT_M))
    if len(bad):
        i, j = bad[0]
        raise AlfredFormatError(
            layout_file,
            "<npy>",
            f"row {i} {'xz'[j]} is {arr[i, j]}; expected finite positions with |value| <= "
            f"{POSITION_LIMIT_M:g}",
        )
    return {"x": arr[:, 0].astype(np.float32).tolist(), "z": arr[:, 1].astype(np.float32).tolist()}


def _read_openable(open_file: Path) -> dict[str, list]:
    """Openable receptacles {class, x, z} of a ``FloorPlanN-openable.json`` (keyed by objectId)."""
    try:
        entries = json.loads(open_file.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise AlfredFormatError(open_file, "<json>", f"invalid JSON: {exc}") from exc
    openable: dict[str, list] = {"class": [], "x": [], "z": []}
    for object_id in entries:
        cls, x, z = _parse_object_id(object_id, str(open_file), "<keys>")
        openable["class"].append(cls)
        openable["x"].append(x)
        openable["z"].append(z)
    return openable


def _parse_object_id(object_id: str, file: str, where: str) -> tuple[str, float, float]:
    parts = str(object_id).split("|")
    try:
        x, z = float(parts[1]), float(parts[3])
    except (IndexError, ValueError) as exc:
        raise AlfredFormatError(
            file, where, f"expected an objectId 'Class|x|y|z', got {object_id!r}"
        ) from exc
    where = f"{where}[{object_id!r}]"
    return (
        parts[0],
        checked_number(x, POSITION_LIMIT_M, file, where),
        checked_number(z, POSITION_LIMIT_M, file, where),
    )


# --- parsing one trial -----------------------------------------------------------------------------


def _get(obj: Any, key: str | int, file: str, path: str, kind: type | tuple[type, ...] | None = None) -> Any:
    """obj[key] with an AlfredFormatError naming the field when it is missing or of the wrong type."""
    full = f"{path}.{key}" if isinstance(key, str) and path else (f"{path}[{key}]" if path else str(key))
    try:
        value = obj[key]
    except (KeyError, IndexError, TypeError):
        raise AlfredFormatError(file, full, "missing") from None
    if kind is not None and not isinstance(value, kind):
        names = kind.__name__ if isinstance(kind, type) else " or ".join(k.__name__ for k in kind)
        raise AlfredFormatError(file, full, f"expected {names}, got {type(value).__name__}")
    return value


def read_traj_json(file: str | os.PathLike) -> dict:
    """Parse a ``traj_data.json``; truncated or invalid JSON raises AlfredFormatError naming the file."""
    file = str(file)
    try:
        with open(file, encoding="utf-8") as fh:
            data = json.load(fh)
    except json.JSONDecodeError as exc:
        raise AlfredFormatError(
            file, "<json>", f"invalid or truncated JSON at line {exc.lineno} column {exc.colno}: {exc.msg}"
        ) from exc
    except UnicodeDecodeError as exc:
        raise AlfredFormatError(file, "<json>", f"not UTF-8: {exc}") from exc
    if not isinstance(data, dict):
        raise AlfredFormatError(file, "<json>", f"expected a JSON object, got {type(data).__name__}")
    return data


def _start_pose(scene: Mapping, file: str) -> dict[str, float]:
    """``scene.init_action``'s x, z, rotation, horizon: finite numbers within ``POSE_LIMITS``."""
    init = _get(scene, "init_action", file, "scene", Mapping)
    return {
        key: checked_number(
            _get(init, key, file, "scene.init_action"), limit, file, f"scene.init_action.{key}"
        )
        for key, limit in POSE_LIMITS.items()
    }


def _scene_objects(scene: Mapping, file: str) -> dict[str, list]:
    """{class, x, z} of ``scene.object_poses`` (class = objectName before '_'; positions checked)."""
    poses = _get(scene, "object_poses", file, "scene", list)
    out: dict[str, list] = {"class": [], "x": [], "z": []}
    for k, entry in enumerate(poses):
        where = f"scene.object_poses[{k}]"
        name = _get(entry, "objectName", file, where, str)
        position = _get(entry, "position", file, where, Mapping)
        out["class"].append(name.split("_")[0])
        for axis in ("x", "z"):
            value = _get(position, axis, file, f"{where}.position")
            out[axis].append(checked_number(value, POSITION_LIMIT_M, file, f"{where}.position.{axis}"))
    return out


def _discrete_action(low: Mapping, file: str, where: str) -> str:
    disc = low.get("discrete_action") if isinstance(low, Mapping) else None
    name = disc.get("action") if isinstance(disc, Mapping) else None
    field_name = f"{where}.discrete_action.action"
    if name is None:
        api = low.get("api_action") if isinstance(low, Mapping) else None
        name = api.get("action") if isinstance(api, Mapping) else None
        field_name = f"{where}.api_action.action"
    if name is None:
        raise AlfredFormatError(file, f"{where}.discrete_action.action", "missing")
    discrete = API_TO_DISCRETE.get(name, name)
    if discrete not in EXECUTABLE_ACTIONS:
        raise AlfredFormatError(
            file,
            field_name,
            f"unknown action {name!r}; expected one of {list(EXECUTABLE_ACTIONS)} or their api names",
        )
    return discrete


def step_object(low: Mapping, action: str, file: str, where: str) -> str | None:
    """Object class of a low action (docs/design.md 6.2).

    receptacleObjectId, else objectId, class before '|'.
    """
    if action not in INTERACTION_ACTIONS:
        return None
    api = _get(low, "api_action", file, where, Mapping)
    object_id = api.get("receptacleObjectId") or api.get("objectId")
    if not object_id or not isinstance(object_id, str):
        raise AlfredFormatError(
            file,
            f"{where}.api_action.objectId",
            f"interaction {action} without an objectId / receptacleObjectId",
        )
    return object_id.split("|")[0]


def _step_class(
    low: Mapping,
    action: str,
    file: str,
    where: str,
    unknown_objects: str,
    unknown_counts: dict[str, int] | None,
) -> str | None:
    """The vocabulary class a step acts on, or None (no object, NoObject, or unknown under 'no_object')."""
    obj = step_object(low, action, file, where)
    if obj is not None and obj not in OBJECT_TO_ID:
        if unknown_objects == "error":
            raise AlfredFormatError(
                file,
                f"{where}.api_action.objectId",
                f"object class {obj!r} is not in the {len(OBJECT_TO_ID)}-class vocabulary (docs/design.md, "
                "6.2); "
                "pass unknown_objects='no_object' to map it to NoObject",
            )
        if unknown_counts is not None:
            unknown_counts[obj] = unknown_counts.get(obj, 0) + 1
        return None
    return None if obj == NO_OBJECT else obj


def _plan_steps(
    data: Mapping, file: str, unknown_objects: str, unknown_counts: dict[str, int] | None
) -> tuple[list[str], list[str | None], list[int]]:
    """(actions, objects, high_idx) of ``plan.low_actions``, each ending with the final stop step."""
    lows = _get(_get(data, "plan", file, "", Mapping), "low_actions", file, "plan", list)
    if not lows:
        raise AlfredFormatError(file, "plan.low_actions", "expected at least one low action, got []")
    actions: list[str] = []
    objects: list[str | None] = []
    high_idx: list[int] = []
    for j, low in enumerate(lows):
        where = f"plan.low_actions[{j}]"
        action = _discrete_action(low, file, where)  # low is a Mapping from here on
        objects.append(_step_class(low, action, file, where, unknown_objects, unknown_counts))
        actions.append(action)
        previous = high_idx[-1] if high_idx else 0
        high_idx.append(checked_index(low.get("high_idx", previous), previous, file, f"{where}.high_idx"))
    return actions + [STOP_ACTION], objects + [None], high_idx + [high_idx[-1]]


def _resolve_image(raw_dir: Path, name: str) -> Path | None:
    path = raw_dir / name
    if path.is_file():
        return path
    stem = Path(name).stem
    for suffix in IMAGE_SUFFIXES:
        alt = raw_dir / (stem + suffix)
        if alt.is_file():
            return alt
    return None


def _read_frame(trial_dir: Path, name: str, file: str, field: str, decode: bool) -> tuple[str, bytes]:
    """(path, bytes) of a frame file inside the trial folder, checked to be an image PIL can read."""
    raw_dir = trial_dir / "raw_images"
    path = _resolve_image(raw_dir, name)
    if path is None:
        raise AlfredFormatError(file, field, f"frame file {raw_dir / name} not found (.png/.jpg)")
    inside(path, trial_dir, file, field)
    data = path.read_bytes()
    check_image(data, path, file, field, decode=decode)
    return str(path), data


def trial_frames(
    data: Mapping, trial_dir: Path, num_low: int, file: str, *, decode: bool = False
) -> list[tuple[str, bytes]]:
    """(path, bytes) of the frames E.T. keeps: the first image of each low action, then the last (for stop).

    Empty when the trial has no ``images`` list or no ``raw_images/`` folder (no pixels). ``image_name``
    may say ``.png`` while the file is ``.jpg`` (or the other way round); both are accepted. Every name must
    be a file name inside ``raw_images/`` (no ``..``, no absolute path) and every frame read must resolve
    inside the trial folder (no symlink out of it) and be an image (PIL ``verify``; a full decode when
    ``decode``).
    """
    images = data.get("images")
    raw_dir = trial_dir / "raw_images"
    if not images or not raw_dir.is_dir():
        return []
    if not isinstance(images, list):
        raise AlfredFormatError(file, "images", f"expected a list, got {type(images).__name__}")
    first: dict[int, int] = {}
    for k, image in enumerate(images):
        low_idx = _get(image, "low_idx", file, f"images[{k}]", int)
        name = _get(image, "image_name", file, f"images[{k}]", str)
        plain_file_name(name, raw_dir, file, f"images[{k}].image_name")
        first.setdefault(low_idx, k)
    missing = [i for i in range(num_low) if i not in first]
    if missing:
        raise AlfredFormatError(
            file,
            "images",
            f"no image for low_idx {missing[:5]}; expected images for every low action 0..{num_low - 1}",
        )
    chosen = [first[i] for i in range(num_low)] + [len(images) - 1]
    return [
        _read_frame(trial_dir, images[k]["image_name"], file, f"images[{k}].image_name", decode)
        for k in chosen
    ]


def _annotation_texts(anns: list, chosen: int, file: str) -> list[tuple[str, list[str]]]:
    """(goal, instructions) of the first ``chosen`` annotations, stripped; empty ones are errors."""
    out = []
    for i, ann in enumerate(anns[:chosen]):
        where = f"turk_annotations.anns[{i}]"
        goal = _get(ann, "task_desc", file, where, str).strip()
        steps = _get(ann, "high_descs", file, where, list)
        if not goal:
            raise AlfredFormatError(file, f"{where}.task_desc", "empty goal")
        if not steps:
            raise AlfredFormatError(file, f"{where}.high_descs", "empty step list")
        for k, s in enumerate(steps):
            if not isinstance(s, str):
                raise AlfredFormatError(
                    file, f"{where}.high_descs[{k}]", f"expected str, got {type(s).__name__}"
                )
        out.append((goal, [s.strip() for s in steps]))
    return out


def trial_rows(
    trial_dir: str | os.PathLike,
    split: str,
    layouts: LayoutStore,
    *,
    annotations: Literal["all", "first"] = "all",
    unknown_objects: Literal["error", "no_object"] = "error",
    unknown_counts: dict[str, int] | None = None,
    split_dir: str | os.PathLike | None = None,
    embed_frames: bool = False,
) -> list[dict[str, Any]]:
    """All rows (one per annotation) of one trial folder; raises AlfredFormatError on bad input.

    ``embed_frames`` returns frames as ``{"bytes", "path"}`` (for Parquet shards; each frame fully decoded
    once as a check) instead of file paths.
    """
    trial_dir = Path(trial_dir)
    file = str(trial_dir / "traj_data.json")
    data = read_traj_json(file)
    task_id = _get(data, "task_id", file, "", str)
    scene = _get(data, "scene", file, "", Mapping)
    floor_plan = _get(scene, "floor_plan", file, "scene", str)
    pose = _start_pose(scene, file)
    objects_in_scene = _scene_objects(scene, file)
    reachable, openable = layouts.get(floor_plan, file)
    anns = _get(_get(data, "turk_annotations", file, "", Mapping), "anns", file, "turk_annotations", list)
    if not anns:
        raise AlfredFormatError(file, "turk_annotations.anns", "expected at least one annotation, got []")
    # the leaderboard splits have no plan; a train / valid trial without one is an error (in _plan_steps)
    planless = split in PLANLESS_SPLITS or (split not in SPLITS and "plan" not in data)
    actions: list[str] = []
    objects: list[str | None] = []
    high_idx: list[int] = []
    frames: list[Any] = []
    if planless:
        task_type = str(data.get("task_type", ""))
    else:
        task_type = _get(data, "task_type", file, "", str)
        actions, objects, high_idx = _plan_steps(data, file, unknown_objects, unknown_counts)
        read = trial_frames(data, trial_dir, len(actions) - 1, file, decode=embed_frames)
        frames = (
            [{"bytes": b, "path": Path(p).name} for p, b in read] if embed_frames else [p for p, _ in read]
        )
    common = {
        "task_id": task_id,
        "trial": trial_dir.relative_to(split_dir).as_posix() if split_dir else trial_dir.name,
        "split": split,
        "task_type": task_type,
        "floor_plan": floor_plan,
        "actions": actions,
        "objects": objects,
        "high_idx": high_idx,
        "frames": frames,
        "start_pose": pose,
        "object_positions": {key: objects_in_scene[key] + openable[key] for key in ("class", "x", "z")},
        "reachable_positions": reachable,
    }
    texts = _annotation_texts(anns, 1 if annotations == "first" else len(anns), file)
    rows = [{**common, "annotation_index": i, "goal": g, "instructions": s} for i, (g, s) in enumerate(texts)]
    return [{key: row[key] for key in FEATURES} for row in rows]


def iter_raw_rows(
    trial_dirs: Sequence[str],
    split: str,
    layouts_dir: str,
    split_dir: str,
    annotations: str = "all",
    skip_invalid: bool = False,
    unknown_objects: str = "error",
    report: SkipReport | None = None,
    report_path: str | None = None,
    embed_frames: bool = False,
) -> Iterator[dict[str, Any]]:
    """Rows of the given trial folders in order (the generator behind load_alfred and build_alfred)."""
    layouts = LayoutStore(layouts_dir)
    report = report if report is not None else SkipReport()
    unknown_before = dict(report.unknown_objects)
    for trial_dir in trial_dirs:
        try:
            rows = trial_rows(
                trial_dir,
                split,
                layouts,
                annotations=annotations,  # type: ignore[arg-type]
                unknown_objects=unknown_objects,
                unknown_counts=report.unknown_objects,  # type: ignore[arg-type]
                split_dir=split_dir,
                embed_frames=embed_frames,
            )
        except (AlfredFormatError, OSError) as exc:
            if not skip_invalid:
                raise
            entry = {
                "trial": str(trial_dir),
                "file": getattr(exc, "file", str(trial_dir)),
                "field": getattr(exc, "field", "<io>"),
                "reason": str(exc),
            }
            _report_skipped([entry], report, report_path)
            continue
        yield from rows
    if unknown_before != report.unknown_objects:
        new = {k: v - unknown_before.get(k, 0) for k, v in report.unknown_objects.items()}
        new = {k: v for k, v in new.items() if v}
        logger.warning("unknown object classes mapped to NoObject: %s", new)
        if report_path:
            _append_lines(
                report_path, [{"kind": "unknown_object", "class": k, "count": v} for k, v in new.items()]
            )


def _stamp(trials: Sequence[Path], layouts_dir: Path) -> str:
    """What the rows depend on, so the datasets cache is redone when it changes.

    Each trial file's path, size and mtime (and its ``raw_images/`` folder's, whose entries are the frames),
    and the content of the layout files (small: a few MiB for all floor plans).
    """
    h = hashlib.sha256()
    for trial in trials:
        for path in (trial / "traj_data.json", trial / "raw_images"):
            if path.exists():
                st = path.stat()
                h.update(f"{path}|{st.st_size}|{st.st_mtime_ns}\n".encode())
    for pattern in ("FloorPlan*-layout.npy", "FloorPlan*-openable.json"):
        for path in sorted(layouts_dir.glob(pattern)):
            h.update(f"{path.name}|".encode() + path.read_bytes())
    return h.hexdigest()[:16]


def _report_skipped(entries: list[dict[str, str]], report: SkipReport, report_path: str | None) -> None:
    """Log skipped trials / rows, add them to ``report`` and append them to ``report_path`` (JSON lines)."""
    for entry in entries:
        logger.warning("skipping invalid %s: %s", entry["trial"], entry["reason"])
    report.skipped += entries
    if report_path:
        _append_lines(report_path, [{"kind": "skipped", **e} for e in entries])


# --- public entry point ----------------------------------------------------------------------------


def _looks_like_repo_id(source: str) -> bool:
    parts = source.split("/")
    return (
        1 <= len(parts) <= 2
        and all(p and not p.startswith(".") for p in parts)
        and not source.startswith("/")
    )


def hub_dataset_id(source: str | os.PathLike | None) -> str | None:
    """Return ``source`` where ``load_alfred`` reads it from the Hub (a repo id, no local folder), else None.

    What a model card may name as its training data: a local path is never published.
    """
    if not source or Path(source).exists() or not _looks_like_repo_id(str(source)):
        return None
    return str(source)


def _load_raw(
    raw_root: Path,
    split: str,
    *,
    streaming: bool,
    layouts_dir: str | os.PathLike | None,
    report_path: str | None,
    cache_dir: str | None,
    **options: Any,
) -> datasets.Dataset | datasets.IterableDataset:
    """Rows of a raw ``json_2.1.0`` split, generated trial by trial (``options``: iter_raw_rows')."""
    trials = list_trials(raw_root, split)
    layouts = Path(layouts_dir) if layouts_dir is not None else default_layouts_dir(raw_root)
    gen_kwargs: dict[str, Any] = {
        "trial_dirs": [str(t) for t in trials],
        "split": split,
        "layouts_dir": str(layouts),
        "split_dir": str(raw_root / split),
        "report_path": report_path,
        **options,
    }
    if streaming:
        return datasets.IterableDataset.from_generator(
            iter_raw_rows, features=FEATURES, gen_kwargs=gen_kwargs, split=datasets.NamedSplit(split)
        )
    key = json.dumps({k: v for k, v in gen_kwargs.items() if k != "trial_dirs"}, sort_keys=True)
    fingerprint = hashlib.sha256(f"{key}|{_stamp(trials, layouts)}|{_CODE_VERSION}".encode()).hexdigest()[:32]
    if report_path:  # the report is written by the generator: make sure it runs
        fingerprint = uuid.uuid4().hex
    try:
        return datasets.Dataset.from_generator(
            iter_raw_rows,
            features=FEATURES,
            gen_kwargs=gen_kwargs,
            split=datasets.NamedSplit(split),
            fingerprint=fingerprint,
            cache_dir=cache_dir,
        )
    except datasets.exceptions.DatasetGenerationError as exc:  # surface our error, not the wrapper
        cause = exc.__cause__
        if isinstance(cause, (AlfredFormatError, OSError)):
            raise cause from None
        raise


class _Reading(NamedTuple):
    """How a split of shards is read: streamed or not, bad rows skipped or not, where skips are reported."""

    streaming: bool
    skip_invalid: bool
    report_path: str | None
    cache_dir: str | None


def _load_parquet(folder: Path, split: str, reading: _Reading) -> datasets.Dataset | datasets.IterableDataset:
    """Rows of a split's Parquet shards, all checked first (shard set, files, every row's values)."""
    streaming, skip_invalid, report_path, cache_dir = reading
    files = split_files(folder, split)
    if not files:
        raise FileNotFoundError(
            f"{folder}: neither raw ALFRED (json_2.1.0/<split>/...) nor Parquet shards for split {split!r} "
            f"(expected data/{split}-*.parquet)"
        )
    check_shard_set(files, split)
    for file in files:
        check_shard_file(file, FEATURES.arrow_schema)
    stamps = Path(cache_dir or datasets.config.HF_DATASETS_CACHE) / "liam_hf_checked_frames"
    bad = sorted(
        invalid_rows(files) + frame_problems(files, stamps), key=lambda b: (files.index(b.file), b.row)
    )
    if bad and not skip_invalid:
        raise bad[0].error
    ds = datasets.load_dataset(
        "parquet",
        data_files={split: files},
        split=split,
        streaming=streaming,
        features=FEATURES,
        cache_dir=cache_dir,
    )
    if not bad:
        return ds
    entries = [
        {"trial": b.trial, "file": b.file, "field": b.error.field, "reason": str(b.error)} for b in bad
    ]
    _report_skipped(entries, SkipReport(), report_path)
    keys = {(b.trial, b.annotation_index) for b in bad}
    return ds.filter(lambda t, a: (t, a) not in keys, input_columns=["trial", "annotation_index"])


def _load_hub(repo_id: str, split: str, reading: _Reading) -> datasets.Dataset | datasets.IterableDataset:
    """A Hub dataset repo written by build_alfred.py.

    Map-style: its shards are downloaded (or found in the local Hub cache, offline) and read as a folder, with
    every check; streaming reads from the Hub after checking the shard set by the repo's file names.
    """
    import huggingface_hub

    streaming, cache_dir = reading.streaming, reading.cache_dir
    pattern = f"data/{split}-*.parquet"
    try:
        if streaming:
            names = huggingface_hub.HfApi().list_repo_files(repo_id, repo_type="dataset")
        else:
            folder = huggingface_hub.snapshot_download(
                repo_id, repo_type="dataset", allow_patterns=[pattern, "README.md"]
            )
    except OSError as exc:  # not found, offline without a cached copy, no network (HTTP errors are OSErrors)
        raise ConnectionError(
            f"{repo_id}: cannot get this Hub dataset ({type(exc).__name__}: {exc})"
        ) from exc
    if not streaming:
        return _load_parquet(Path(folder), split, reading._replace(streaming=False))
    check_shard_set(sorted(f"{repo_id}/{n}" for n in names if fnmatch.fnmatch(n, pattern)), split)
    return datasets.load_dataset(repo_id, split=split, streaming=True, cache_dir=cache_dir, features=FEATURES)


def load_alfred(
    source: str | os.PathLike,
    split: str,
    *,
    streaming: bool = False,
    annotations: Literal["all", "first"] = "all",
    layouts_dir: str | os.PathLike | None = None,
    skip_invalid: bool = False,
    unknown_objects: Literal["error", "no_object"] = "error",
    report_path: str | os.PathLike | None = None,
    cache_dir: str | None = None,
) -> datasets.Dataset | datasets.IterableDataset:
    """Load one ALFRED split as rows of ``FEATURES`` (one row per language annotation; docs/design.md 4.1).

    ``source``: a raw ALFRED ``json_2.1.0`` folder or its parent, a folder of Parquet shards written by
    ``datasets_scripts/build_alfred.py``, or a Hub dataset repo id. ``annotations="first"`` keeps one row per
    trial. ``layouts_dir`` defaults to ``layouts/`` beside ``json_2.1.0``. Bad trials (or shard rows) raise
    AlfredFormatError (file + field + expectation); with ``skip_invalid`` they are skipped, logged, and
    listed in ``report_path`` (JSON lines; read it with ``SkipReport.read``) when given. A broken or
    incomplete set of shards is an error either way. ``unknown_objects="no_object"`` maps classes outside the
    vocabulary to no object and counts them in the report instead of raising.
    """
    if annotations not in ("all", "first"):
        raise ValueError(f"annotations must be 'all' or 'first', got {annotations!r}")
    if unknown_objects not in ("error", "no_object"):
        raise ValueError(f"unknown_objects must be 'error' or 'no_object', got {unknown_objects!r}")
    report = str(report_path) if report_path else None
    if report:  # started afresh here, appended to while loading (per shard when streaming)
        Path(report).write_text("", encoding="utf-8")
    raw_root = resolve_raw_root(source) if Path(source).exists() else None
    if raw_root is not None:
        options = {
            "annotations": annotations,
            "skip_invalid": skip_invalid,
            "unknown_objects": unknown_objects,
        }
        return _load_raw(
            raw_root,
            split,
            streaming=streaming,
            layouts_dir=layouts_dir,
            report_path=report,
            cache_dir=cache_dir,
            **options,
        )
    path = Path(source)
    reading = _Reading(streaming, skip_invalid, report, cache_dir)
    if path.is_dir():
        ds = _load_parquet(path, split, reading)
    elif not _looks_like_repo_id(str(source)):
        raise FileNotFoundError(f"{source}: no such folder (and not a Hub dataset repo id 'owner/name')")
    else:
        ds = _load_hub(str(source), split, reading)
    if annotations == "first":
        ds = ds.filter(lambda row: row["annotation_index"] == 0)
    return ds


#: Bumped when the row contents produced from the same files change (invalidates datasets' cache).
_CODE_VERSION = "alfred-rows-3"
