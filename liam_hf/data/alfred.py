"""ALFRED reader: raw ``json_2.1.0`` folders, Parquet shards or a Hub repo -> ``datasets`` rows (DESIGN 4.1, 6).

One row per language annotation. Rows are self-contained for the semantic maps of DESIGN 4.2: they carry
the start pose, the object positions (pickupable objects from ``scene.object_poses`` and the openable
receptacles of the layout) and the reachable floor positions of the layout, nothing else from the plan
than the expert actions (and the objects they act on, the training targets).

Raw trials are read with generators (``Dataset.from_generator`` / ``IterableDataset.from_generator``)
so memory stays flat whatever the split size.
"""

from __future__ import annotations

import glob
import hashlib
import json
import logging
import os
import uuid
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import datasets
import numpy as np

from liam_hf.processing.processing_liam import (
    ACTIONS,
    API_TO_DISCRETE,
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

#: Declared row schema (DESIGN 4.1). ``objects`` holds ``None`` where a step acts on no object.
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
        "actions": datasets.List(_str),  # discrete names (DESIGN 6.1), ending with <<stop>>
        "objects": datasets.List(_str),  # one per action: object class (DESIGN 6.2) or None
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


class AlfredFormatError(ValueError):
    """A trial file that does not follow the ALFRED format; names the file, the field and what was expected."""

    def __init__(self, file: str | os.PathLike, field: str, problem: str) -> None:
        self.file = str(file)
        self.field = field
        self.problem = problem
        super().__init__(f"{self.file}: field {field!r}: {problem}")


@dataclass
class SkipReport:
    """What ``skip_invalid`` left out, and why (one entry per skipped trial), plus unknown-object counts."""

    skipped: list[dict[str, str]] = field(default_factory=list)
    unknown_objects: dict[str, int] = field(default_factory=dict)

    def to_json(self) -> str:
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
    """The ``json_2.1.0`` folder for ``source`` (that folder itself or its parent), or None if not raw ALFRED."""
    path = Path(source)
    if (path / "json_2.1.0").is_dir():
        return path / "json_2.1.0"
    has_splits = path.is_dir() and any((path / s).is_dir() for s in SPLITS)
    if has_splits and not list(path.glob("*.parquet")) and not list(path.glob("data/*.parquet")):
        return path
    return None


def default_layouts_dir(json_root: Path) -> Path:
    """``layouts`` beside the ``json_2.1.0`` folder (DESIGN 4.1); also one level up (``original_samples/``)."""
    for candidate in (json_root.parent / "layouts", json_root.parent.parent / "layouts"):
        if candidate.is_dir():
            return candidate
    return json_root.parent / "layouts"


# --- layouts ---------------------------------------------------------------------------------------


class LayoutStore:
    """Loads and caches ``FloorPlanN-layout.npy`` (reachable positions) and ``-openable.json`` per floor plan."""

    def __init__(self, layouts_dir: str | os.PathLike) -> None:
        self.dir = Path(layouts_dir)
        self._cache: dict[str, tuple[dict[str, list], dict[str, list]]] = {}

    def get(self, floor_plan: str, trial_file: str) -> tuple[dict[str, list], dict[str, list]]:
        """(reachable {x, z}, openable receptacles {class, x, z}) for a floor plan."""
        if floor_plan in self._cache:
            return self._cache[floor_plan]
        layout_file = self.dir / f"{floor_plan}-layout.npy"
        if not layout_file.is_file():
            raise AlfredFormatError(
                trial_file,
                "scene.floor_plan",
                f"no layout {layout_file} for {floor_plan!r}; pass layouts_dir= (the folder of "
                "FloorPlanN-layout.npy files, `layouts/` beside json_2.1.0 by default)",
            )
        try:
            arr = np.load(layout_file, allow_pickle=False)
        except Exception as exc:
            raise AlfredFormatError(layout_file, "<npy>", f"cannot read layout: {exc}") from exc
        if arr.ndim != 2 or arr.shape[1] != 2:
            raise AlfredFormatError(
                layout_file, "<npy>", f"expected an (N, 2) array of [x, z], got {arr.shape}"
            )
        reachable = {"x": arr[:, 0].astype(np.float32).tolist(), "z": arr[:, 1].astype(np.float32).tolist()}
        openable: dict[str, list] = {"class": [], "x": [], "z": []}
        open_file = self.dir / f"{floor_plan}-openable.json"
        if open_file.is_file():
            try:
                entries = json.loads(open_file.read_text(encoding="utf-8"))
            except json.JSONDecodeError as exc:
                raise AlfredFormatError(open_file, "<json>", f"invalid JSON: {exc}") from exc
            for object_id in entries:
                cls, x, z = _parse_object_id(object_id, str(open_file), "<keys>")
                openable["class"].append(cls)
                openable["x"].append(x)
                openable["z"].append(z)
        self._cache[floor_plan] = (reachable, openable)
        return reachable, openable


def _parse_object_id(object_id: str, file: str, where: str) -> tuple[str, float, float]:
    parts = str(object_id).split("|")
    try:
        return parts[0], float(parts[1]), float(parts[3])
    except (IndexError, ValueError) as exc:
        raise AlfredFormatError(
            file, where, f"expected an objectId 'Class|x|y|z', got {object_id!r}"
        ) from exc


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
    if discrete not in ACTIONS[:12]:
        raise AlfredFormatError(
            file,
            field_name,
            f"unknown action {name!r}; expected one of {list(ACTIONS[:12])} or their api names",
        )
    return discrete


def step_object(low: Mapping, action: str, file: str, where: str) -> str | None:
    """Object class of a low action (DESIGN 6.2): receptacleObjectId, else objectId, class before '|'."""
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


def trial_frames(data: Mapping, trial_dir: Path, num_low: int, file: str) -> list[str]:
    """Paths of the frames E.T. keeps: the first image of each low action, then the last image (for stop).

    Empty when the trial has no ``images`` list or no ``raw_images/`` folder (no pixels). ``image_name``
    may say ``.png`` while the file is ``.jpg`` (or the other way round); both are accepted.
    """
    images = data.get("images")
    raw_dir = trial_dir / "raw_images"
    if not images or not raw_dir.is_dir():
        return []
    if not isinstance(images, list):
        raise AlfredFormatError(file, "images", f"expected a list, got {type(images).__name__}")
    first: dict[int, Mapping] = {}
    for k, image in enumerate(images):
        low_idx = _get(image, "low_idx", file, f"images[{k}]", int)
        _get(image, "image_name", file, f"images[{k}]", str)
        first.setdefault(low_idx, image)
    missing = [i for i in range(num_low) if i not in first]
    if missing:
        raise AlfredFormatError(
            file,
            "images",
            f"no image for low_idx {missing[:5]}; expected images for every low action 0..{num_low - 1}",
        )
    chosen = [first[i] for i in range(num_low)] + [images[-1]]
    paths = []
    for image in chosen:
        resolved = _resolve_image(raw_dir, image["image_name"])
        if resolved is None:
            k = images.index(image)
            raise AlfredFormatError(
                file,
                f"images[{k}].image_name",
                f"frame file {raw_dir / image['image_name']} not found (.png/.jpg)",
            )
        paths.append(str(resolved))
    return paths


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

    ``embed_frames`` returns frames as ``{"bytes", "path"}`` (for Parquet shards) instead of file paths.
    """
    trial_dir = Path(trial_dir)
    file = str(trial_dir / "traj_data.json")
    data = read_traj_json(file)
    rel = trial_dir.relative_to(split_dir).as_posix() if split_dir else trial_dir.name
    task_id = _get(data, "task_id", file, "", str)
    scene = _get(data, "scene", file, "", Mapping)
    floor_plan = _get(scene, "floor_plan", file, "scene", str)
    init = _get(scene, "init_action", file, "scene", Mapping)
    pose = {
        k: float(_get(init, k, file, "scene.init_action", (int, float)))
        for k in ("x", "z", "rotation", "horizon")
    }
    poses = _get(scene, "object_poses", file, "scene", list)
    obj_pos: dict[str, list] = {"class": [], "x": [], "z": []}
    for k, entry in enumerate(poses):
        name = _get(entry, "objectName", file, f"scene.object_poses[{k}]", str)
        position = _get(entry, "position", file, f"scene.object_poses[{k}]", Mapping)
        obj_pos["class"].append(name.split("_")[0])
        obj_pos["x"].append(
            float(_get(position, "x", file, f"scene.object_poses[{k}].position", (int, float)))
        )
        obj_pos["z"].append(
            float(_get(position, "z", file, f"scene.object_poses[{k}].position", (int, float)))
        )
    reachable, openable = layouts.get(floor_plan, file)
    for key in ("class", "x", "z"):
        obj_pos[key] = obj_pos[key] + openable[key]

    anns = _get(_get(data, "turk_annotations", file, "", Mapping), "anns", file, "turk_annotations", list)
    if not anns:
        raise AlfredFormatError(file, "turk_annotations.anns", "expected at least one annotation, got []")

    # the leaderboard splits have no plan; a train / valid trial without one is an error (below)
    planless = split in PLANLESS_SPLITS or (split not in SPLITS and "plan" not in data)
    actions: list[str] = []
    objects: list[str | None] = []
    high_idx: list[int] = []
    frames: list[Any] = []
    if not planless:
        task_type = _get(data, "task_type", file, "", str)
        lows = _get(_get(data, "plan", file, "", Mapping), "low_actions", file, "plan", list)
        if not lows:
            raise AlfredFormatError(file, "plan.low_actions", "expected at least one low action, got []")
        for j, low in enumerate(lows):
            where = f"plan.low_actions[{j}]"
            action = _discrete_action(low, file, where)
            obj = step_object(low, action, file, where)
            if obj is not None and obj not in OBJECT_TO_ID:
                if unknown_objects == "error":
                    raise AlfredFormatError(
                        file,
                        f"{where}.api_action.objectId",
                        f"object class {obj!r} is not in the 82-class vocabulary (DESIGN 6.2); "
                        "pass unknown_objects='no_object' to map it to NoObject",
                    )
                if unknown_counts is not None:
                    unknown_counts[obj] = unknown_counts.get(obj, 0) + 1
                obj = None
            if obj == NO_OBJECT:
                obj = None
            actions.append(action)
            objects.append(obj)
            high_idx.append(int(low.get("high_idx", high_idx[-1] if high_idx else 0)))
        actions.append(STOP_ACTION)
        objects.append(None)
        high_idx.append(high_idx[-1])
        paths = trial_frames(data, trial_dir, len(lows), file)
        if embed_frames:
            frames = [{"bytes": Path(p).read_bytes(), "path": Path(p).name} for p in paths]
        else:
            frames = paths
    else:
        task_type = str(data.get("task_type", ""))

    rows = []
    chosen = anns[:1] if annotations == "first" else anns
    for i, ann in enumerate(chosen):
        where = f"turk_annotations.anns[{i}]"
        goal = _get(ann, "task_desc", file, where, str).strip()
        steps = _get(ann, "high_descs", file, where, list)
        if not goal:
            raise AlfredFormatError(file, f"{where}.task_desc", "empty goal")
        if not steps:
            raise AlfredFormatError(file, f"{where}.high_descs", "empty step list")
        instructions = []
        for k, s in enumerate(steps):
            if not isinstance(s, str):
                raise AlfredFormatError(
                    file, f"{where}.high_descs[{k}]", f"expected str, got {type(s).__name__}"
                )
            instructions.append(s.strip())
        rows.append(
            {
                "task_id": task_id,
                "trial": rel,
                "split": split,
                "annotation_index": i,
                "task_type": task_type,
                "floor_plan": floor_plan,
                "goal": goal,
                "instructions": instructions,
                "actions": actions,
                "objects": objects,
                "high_idx": high_idx,
                "frames": frames,
                "start_pose": pose,
                "object_positions": obj_pos,
                "reachable_positions": reachable,
            }
        )
    return rows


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
            report.skipped.append(entry)
            logger.warning("skipping invalid trial %s: %s", trial_dir, exc)
            if report_path:
                _append_lines(report_path, [{"kind": "skipped", **entry}])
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


def _stamp(files: Sequence[Path]) -> str:
    """Hash of the trial files' paths, sizes and mtimes, so the datasets cache is redone when they change."""
    h = hashlib.sha256()
    for f in files:
        st = (f / "traj_data.json").stat()
        h.update(f"{f}|{st.st_size}|{st.st_mtime_ns}\n".encode())
    return h.hexdigest()[:16]


# --- public entry point ----------------------------------------------------------------------------


def _parquet_files(root: Path, split: str) -> list[str]:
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


def _looks_like_repo_id(source: str) -> bool:
    parts = source.split("/")
    return (
        1 <= len(parts) <= 2
        and all(p and not p.startswith(".") for p in parts)
        and not source.startswith("/")
    )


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
    """Load one ALFRED split as rows of ``FEATURES`` (one row per language annotation; DESIGN 4.1).

    ``source``: a raw ALFRED ``json_2.1.0`` folder or its parent, a folder of Parquet shards written by
    ``datasets_scripts/build_alfred.py``, or a Hub dataset repo id. ``annotations="first"`` keeps one row per
    trial. ``layouts_dir`` defaults to ``layouts/`` beside ``json_2.1.0``. Bad trials raise AlfredFormatError
    (file + field + expectation); with ``skip_invalid`` they are skipped, logged, and listed in
    ``report_path`` (JSON lines; read it with ``SkipReport.read``) when given. ``unknown_objects="no_object"`` maps classes outside the vocabulary to
    no object and counts them in the report instead of raising.
    """
    if annotations not in ("all", "first"):
        raise ValueError(f"annotations must be 'all' or 'first', got {annotations!r}")
    if unknown_objects not in ("error", "no_object"):
        raise ValueError(f"unknown_objects must be 'error' or 'no_object', got {unknown_objects!r}")
    raw_root = resolve_raw_root(source) if Path(source).exists() else None
    if raw_root is not None:
        trials = list_trials(raw_root, split)
        layouts = Path(layouts_dir) if layouts_dir is not None else default_layouts_dir(raw_root)
        gen_kwargs: dict[str, Any] = {
            "trial_dirs": [str(t) for t in trials],
            "split": split,
            "layouts_dir": str(layouts),
            "split_dir": str(raw_root / split),
            "annotations": annotations,
            "skip_invalid": skip_invalid,
            "unknown_objects": unknown_objects,
            "report_path": str(report_path) if report_path else None,
        }
        if report_path:  # started afresh here, appended to by the generator (per shard when streaming)
            Path(report_path).write_text("", encoding="utf-8")
        if streaming:
            return datasets.IterableDataset.from_generator(
                iter_raw_rows, features=FEATURES, gen_kwargs=gen_kwargs, split=datasets.NamedSplit(split)
            )
        key = json.dumps({k: v for k, v in gen_kwargs.items() if k != "trial_dirs"}, sort_keys=True)
        fingerprint = hashlib.sha256(f"{key}|{_stamp(trials)}|{_CODE_VERSION}".encode()).hexdigest()[:32]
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
    path = Path(source)
    if path.is_dir():
        files = _parquet_files(path, split)
        if not files:
            raise FileNotFoundError(
                f"{path}: neither raw ALFRED (json_2.1.0/<split>/...) nor Parquet shards for split {split!r} "
                f"(expected data/{split}-*.parquet)"
            )
        ds = datasets.load_dataset(
            "parquet",
            data_files={split: files},
            split=split,
            streaming=streaming,
            features=FEATURES,
            cache_dir=cache_dir,
        )
    elif not _looks_like_repo_id(str(source)):
        raise FileNotFoundError(f"{source}: no such folder (and not a Hub dataset repo id 'owner/name')")
    else:
        # a Hub dataset repo written by build_alfred.py (works offline from the local Hub cache)
        ds = datasets.load_dataset(
            str(source), split=split, streaming=streaming, cache_dir=cache_dir, features=FEATURES
        )
    if annotations == "first":
        ds = ds.filter(lambda row: row["annotation_index"] == 0)
    return ds


#: Bumped when the row contents produced from the same files change (invalidates datasets' cache).
_CODE_VERSION = "alfred-rows-1"
