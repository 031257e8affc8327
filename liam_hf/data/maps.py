"""Semantic maps rasterised from ALFRED metadata, without a simulator or depth (docs/design.md 4.2).

FILM's conventions: a 240 x 240 grid of 5 cm cells (12 m square) with the agent's start at the centre cell
(120, 120) and its start heading along +column (FILM's heading 0, "east"); turning right goes towards +row.
Channels: 0 obstacles, 1 explored area, 2 current location (5 x 5 cell blob), 3 past locations (the blobs of
steps 0..t), then one channel per configured object class. Output pooled to ``resolution`` (60) by
averaging.

Map ``t`` is what the agent knows at step ``t``: the pose after actions ``0..t-1`` (dead reckoning; expert
actions always succeed) and everything seen from the poses of steps ``0..t``. Changing actions from step
``k`` on therefore leaves maps ``0..k`` unchanged. Object positions are those of the row (the scene's
objects and openable receptacles), never the plan's targets.

Everything is vectorised with numpy over steps and rays; cumulative channels are computed from the first
step at which each cell was seen, so the cost is one pass of ray casting over the distinct poses.
"""

from __future__ import annotations

import glob
import os
from collections.abc import Mapping, Sequence
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from liam_hf.data.checks import (
    POSE_LIMITS,
    POSITION_LIMIT_M,
    AlfredFormatError,
    checked_number,
    number_problem,
)
from liam_hf.data.labels import action_names

GRID_CELLS = 240  #: cells per side
CELL = 0.05  #: metres per cell
CENTRE = GRID_CELLS // 2  #: the start cell (row and column)
STEP_M = 0.25  #: MoveAhead_25 distance, the lattice of poses
CAMERA_HEIGHT = 1.55  #: metres above the floor
HFOV = 60.0  #: horizontal field of view, degrees
VFOV = 60.0  #: vertical field of view, degrees
MAX_DEPTH = 5.0  #: metres the camera sees at most
BLOB = 2  #: half-size of the 5 x 5 location blob and of an object's footprint, in cells
OBJECT_DEPTH = 0.75  #: metres past a ray's first obstacle where objects (on / in furniture) are still seen
NUM_BASE_CHANNELS = 4

_RAY_SPACING = 0.05  # metres between samples along a ray (one cell; obstacles are 5 x 5 cell squares)
_NUM_RAYS = 121  # over the 60 degree field of view: < 5 cm apart at 5 m


# --- poses -------------------------------------------------------------------------------------------


def dead_reckon(start_pose: Mapping[str, float], actions: Sequence[str]) -> np.ndarray:
    """World poses (T, 4) of x, z, rotation, horizon: row t = the pose after actions 0..t-1, T = len(actions).

    AI2-THOR conventions: rotation 0 faces +z, 90 faces +x; RotateRight adds 90; horizon > 0 looks down.
    """
    n = len(actions)
    out = np.empty((n, 4), dtype=np.float64)
    x, z = float(start_pose["x"]), float(start_pose["z"])
    rot, hor = float(start_pose["rotation"]), float(start_pose["horizon"])
    for t in range(n):
        out[t] = (x, z, rot, hor)
        a = actions[t]
        if a in ("MoveAhead_25", "MoveAhead"):
            quarter = rot / 90.0
            if abs(quarter - round(quarter)) < 1e-9:  # exact unit steps: poses stay on the lattice
                sx, sz = _UNIT[round(quarter) % 4]
            else:
                sx, sz = np.sin(np.deg2rad(rot)), np.cos(np.deg2rad(rot))
            x, z = x + STEP_M * sx, z + STEP_M * sz
        elif a in ("RotateLeft_90", "RotateLeft"):
            rot = (rot - 90.0) % 360.0
        elif a in ("RotateRight_90", "RotateRight"):
            rot = (rot + 90.0) % 360.0
        elif a in ("LookUp_15", "LookUp"):
            hor -= 15.0
        elif a in ("LookDown_15", "LookDown"):
            hor += 15.0
    return out


_UNIT = ((0.0, 1.0), (1.0, 0.0), (0.0, -1.0), (-1.0, 0.0))  # (dx, dz) for rotation 0, 90, 180, 270


def world_to_cells(
    x: np.ndarray, z: np.ndarray, start_pose: Mapping[str, float]
) -> tuple[np.ndarray, np.ndarray]:
    """Map cells (row, col) of world points: start at (120, 120), start heading along +col, right = +row."""
    r0 = np.deg2rad(float(start_pose["rotation"]))
    dx = np.asarray(x, dtype=np.float64) - float(start_pose["x"])
    dz = np.asarray(z, dtype=np.float64) - float(start_pose["z"])
    forward = dx * np.sin(r0) + dz * np.cos(r0)
    right = dx * np.cos(r0) - dz * np.sin(r0)
    return (
        np.rint(CENTRE + right / CELL).astype(np.int64),
        np.rint(CENTRE + forward / CELL).astype(np.int64),
    )


# --- rays --------------------------------------------------------------------------------------------


@lru_cache(maxsize=64)
def _ray_template(heading_deg: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cell offsets (R, S) of samples along the rays of the field of view for a map-frame heading."""
    d = np.arange(1, int(MAX_DEPTH / _RAY_SPACING) + 1) * _RAY_SPACING  # (S,)
    ang = np.deg2rad(heading_deg + np.linspace(-HFOV / 2, HFOV / 2, _NUM_RAYS))  # (R,)
    drow = np.rint(d[None, :] * np.sin(ang)[:, None] / CELL).astype(np.int64)
    dcol = np.rint(d[None, :] * np.cos(ang)[:, None] / CELL).astype(np.int64)
    return drow, dcol, d


def floor_range(horizon: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Visible floor distances [near, far] for camera pitches (degrees, > 0 down).

    docs/design.md 4.2's formula.
    """
    horizon = np.asarray(horizon, dtype=np.float64)
    lower = np.deg2rad(horizon + VFOV / 2)  # the bottom edge of the view, below the horizon
    upper = np.deg2rad(horizon - VFOV / 2)  # the top edge
    with np.errstate(divide="ignore", invalid="ignore"):
        near = np.where(lower >= np.pi / 2, 0.0, np.where(lower > 0, CAMERA_HEIGHT / np.tan(lower), np.inf))
        far = np.where(upper > 0, np.minimum(MAX_DEPTH, CAMERA_HEIGHT / np.tan(upper)), MAX_DEPTH)
    return near, far


def navigable_grid(reachable: Mapping[str, Sequence[float]], start_pose: Mapping[str, float]) -> np.ndarray:
    """Boolean (240, 240): the 0.25 m squares (5 x 5 cells) around the layout's reachable positions."""
    nav = np.zeros((GRID_CELLS, GRID_CELLS), dtype=bool)
    rows, cols = world_to_cells(np.asarray(reachable["x"]), np.asarray(reachable["z"]), start_pose)
    _stamp_blobs(nav, rows, cols)
    return nav


def _blob_offsets() -> tuple[np.ndarray, np.ndarray]:
    r = np.arange(-BLOB, BLOB + 1)
    return np.repeat(r, len(r)), np.tile(r, len(r))


def _stamp_blobs(grid: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> None:
    br, bc = _blob_offsets()
    rr = (np.asarray(rows)[:, None] + br[None]).ravel()
    cc = (np.asarray(cols)[:, None] + bc[None]).ravel()
    ok = (rr >= 0) & (rr < GRID_CELLS) & (cc >= 0) & (cc < GRID_CELLS)
    grid[rr[ok], cc[ok]] = True


def cast_rays(
    nav: np.ndarray, rows: np.ndarray, cols: np.ndarray, heading: np.ndarray, horizon: np.ndarray
) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray]]:
    """Per pose, the flat cell indices (explored floor, obstacles, object-visible cells) seen from it.

    The index arrays may repeat cells (several rays cross one cell).

    A ray runs from the agent to the far edge of the view and stops at its first non-navigable cell (or the
    map edge), which becomes an obstacle. Explored = navigable samples before the stop inside the visible
    floor range; objects are seen up to ``OBJECT_DEPTH`` past the stop (they stand on / in furniture).
    """
    near, far = floor_range(horizon)
    explored, obstacles, visible = [], [], []
    extra = round(OBJECT_DEPTH / _RAY_SPACING)
    for i in range(len(rows)):
        drow, dcol, d = _ray_template(round(float(heading[i])) % 360)
        rr = rows[i] + drow
        cc = cols[i] + dcol
        inb = (rr >= 0) & (rr < GRID_CELLS) & (cc >= 0) & (cc < GRID_CELLS)
        flat = np.where(inb, rr * GRID_CELLS + cc, 0)
        # the agent's own 0.25 m square is floor even where the layout's reachable list leaves it out
        # (about 14 % of expert poses are not in FloorPlanN-layout.npy, which keeps a subset)
        own = (np.abs(drow) <= BLOB) & (np.abs(dcol) <= BLOB)
        is_nav = inb & (nav.ravel()[flat] | own)
        within = d[None, :] <= far[i]
        blocked = (~is_nav & within) | ~inb
        s = blocked.shape[1]
        has_stop = blocked.any(axis=1)
        stop = np.where(has_stop, blocked.argmax(axis=1), s)  # (R,)
        idx = np.arange(s)[None, :]
        before = idx < stop[:, None]
        seen_floor = before & within & (d[None, :] >= near[i])
        explored.append(flat[seen_floor])
        ray_ids = np.nonzero(has_stop)[0]
        stop_cells = flat[ray_ids, stop[ray_ids]]
        obstacles.append(stop_cells[inb[ray_ids, stop[ray_ids]]])
        vis = (idx < (stop[:, None] + extra)) & within & inb
        visible.append(flat[vis])
    return explored, obstacles, visible


# --- the maps ----------------------------------------------------------------------------------------


def _first_seen(cells: list[np.ndarray], times: np.ndarray) -> np.ndarray:
    """(240*240,) first time each cell appears in cells[i] (seen at time times[i]); a large value if never."""
    first = np.full(GRID_CELLS * GRID_CELLS, np.iinfo(np.int64).max, dtype=np.int64)
    for c, t in zip(cells, times, strict=True):
        # one time per assignment, so repeated cells are harmless
        first[c] = np.minimum(first[c], t)
    return first


def _cumulative_pooled(first: np.ndarray, num_steps: int, pool: int) -> np.ndarray:
    """(T, R, R): share of each pooled block's cells whose first-seen time is <= t."""
    res = GRID_CELLS // pool
    block = ((np.arange(GRID_CELLS)[:, None] // pool) * res + np.arange(GRID_CELLS)[None, :] // pool).ravel()
    seen = first < num_steps
    inc = np.zeros((num_steps + 1, res * res), dtype=np.float32)
    np.add.at(inc, (first[seen], block[seen]), 1.0 / (pool * pool))
    return np.cumsum(inc[:num_steps], axis=0).reshape(num_steps, res, res)


def semantic_maps(
    example: Mapping[str, Any],
    *,
    object_classes: Sequence[str] = (),
    resolution: int = 60,
    actions: Sequence[str] | None = None,
) -> np.ndarray:
    """float32 maps (T, 4 + len(object_classes), resolution, resolution) of one row (docs/design.md 4.2).

    ``example`` is a row of ``load_alfred`` (start_pose, reachable_positions, object_positions, actions as
    ``ClassLabel`` ids or names).
    ``actions`` overrides the row's actions (an agent passes the actions done so far plus one placeholder:
    map t only uses actions 0..t-1, T = len(actions)). A row with ``precomputed_maps`` (a folder or file of
    the authors' per-step 240 x 240 x C maps) is read from there instead (``load_precomputed_maps``).
    """
    if GRID_CELLS % resolution:
        raise ValueError(f"resolution must divide {GRID_CELLS}, got {resolution}")
    if example.get("precomputed_maps"):
        return load_precomputed_maps(example["precomputed_maps"], resolution=resolution)
    check_geometry(example)
    pool = GRID_CELLS // resolution
    acts = action_names(example["actions"] if actions is None else actions)
    T = len(acts)
    C = NUM_BASE_CHANNELS + len(object_classes)
    if T == 0:
        return np.zeros((0, C, resolution, resolution), dtype=np.float32)
    start = example["start_pose"]
    poses = dead_reckon(start, acts)
    rows, cols = world_to_cells(poses[:, 0], poses[:, 1], start)
    heading = (poses[:, 2] - float(start["rotation"])) % 360.0  # map frame: 0 = +col, 90 = +row
    nav = navigable_grid(example["reachable_positions"], start)

    # distinct poses, each at the first step it occurs (all channels but 2 are cumulative)
    key = np.stack(
        [rows, cols, np.rint(heading).astype(np.int64), np.rint(poses[:, 3] * 10).astype(np.int64)], 1
    )
    _, first_idx = np.unique(key, axis=0, return_index=True)
    first_idx = np.sort(first_idx)
    explored, obstacles, visible = cast_rays(
        nav, rows[first_idx], cols[first_idx], heading[first_idx], poses[first_idx, 3]
    )
    out = np.zeros((T, C, resolution, resolution), dtype=np.float32)
    out[:, 0] = _cumulative_pooled(_first_seen(obstacles, first_idx), T, pool)
    out[:, 1] = _cumulative_pooled(_first_seen(explored, first_idx), T, pool)

    br, bc = _blob_offsets()
    blob_r = rows[:, None] + br[None]
    blob_c = cols[:, None] + bc[None]
    ok = (blob_r >= 0) & (blob_r < GRID_CELLS) & (blob_c >= 0) & (blob_c < GRID_CELLS)
    t_idx = np.broadcast_to(np.arange(T)[:, None], blob_r.shape)
    cur = np.zeros((T, resolution * resolution), dtype=np.float32)
    np.add.at(cur, (t_idx[ok], (blob_r[ok] // pool) * resolution + blob_c[ok] // pool), 1.0 / (pool * pool))
    out[:, 2] = cur.reshape(T, resolution, resolution)
    past_cells = [np.where(ok[t], blob_r[t] * GRID_CELLS + blob_c[t], -1) for t in range(T)]
    past_cells = [c[c >= 0] for c in past_cells]
    out[:, 3] = _cumulative_pooled(_first_seen(past_cells, np.arange(T)), T, pool)

    if object_classes:
        first_vis = _first_seen(visible, first_idx)
        objs = example.get("object_positions") or {"class": [], "x": [], "z": []}
        cls = np.asarray(objs["class"], dtype=object)
        if len(cls):
            orow, ocol = world_to_cells(np.asarray(objs["x"]), np.asarray(objs["z"]), start)
            inb = (orow >= 0) & (orow < GRID_CELLS) & (ocol >= 0) & (ocol < GRID_CELLS)
            for k, name in enumerate(object_classes):
                sel = np.nonzero((cls == name) & inb)[0]
                if not len(sel):
                    continue
                seen_at = first_vis[orow[sel] * GRID_CELLS + ocol[sel]]
                first = np.full(GRID_CELLS * GRID_CELLS, np.iinfo(np.int64).max, dtype=np.int64)
                fr = (orow[sel][:, None] + br[None]).ravel()
                fc = (ocol[sel][:, None] + bc[None]).ravel()
                ft = np.repeat(seen_at, len(br))
                okf = (fr >= 0) & (fr < GRID_CELLS) & (fc >= 0) & (fc < GRID_CELLS)
                np.minimum.at(first, fr[okf] * GRID_CELLS + fc[okf], ft[okf])
                out[:, NUM_BASE_CHANNELS + k] = np.minimum(_cumulative_pooled(first, T, pool), 1.0)
    return out


def check_geometry(example: Mapping[str, Any]) -> None:
    """Refuse a row whose start pose or positions are not finite and in range (``liam_hf.data.checks``).

    They would give all-zero maps, or crash on a NaN rotation, far from the row that caused it.
    """
    where = f"row {example.get('trial', '?')!r} (annotation {example.get('annotation_index', '?')})"
    start = example["start_pose"]
    for key, limit in POSE_LIMITS.items():
        value = start[key]
        checked_number(
            value.item() if isinstance(value, np.generic) else value, limit, where, f"start_pose.{key}"
        )
    for column in ("object_positions", "reachable_positions"):
        positions = example.get(column) or {}
        for axis in ("x", "z"):
            values = np.asarray(positions.get(axis, []), dtype=np.float64)
            with np.errstate(invalid="ignore"):
                bad = np.nonzero(~np.isfinite(values) | (np.abs(values) > POSITION_LIMIT_M))[0]
            if len(bad):
                problem = number_problem(float(values[bad[0]]), POSITION_LIMIT_M)
                raise AlfredFormatError(where, f"{column}.{axis}[{bad[0]}]", str(problem))


# --- the authors' precomputed maps -----------------------------------------------------------------


def _load_array(path: Path) -> np.ndarray:
    if path.suffix == ".npy":
        return np.load(path, allow_pickle=False)
    if path.suffix == ".npz":
        with np.load(path, allow_pickle=False) as z:
            return z[z.files[0]]
    if path.suffix in (".pt", ".pth"):
        import torch

        return torch.load(path, map_location="cpu", weights_only=True).numpy()
    raise ValueError(f"{path}: unsupported map file (expected .npy, .npz or .pt)")


def load_precomputed_maps(
    source: str | os.PathLike | np.ndarray | Sequence[np.ndarray], *, resolution: int = 60
) -> np.ndarray:
    """Per-step maps in the authors' format (240 x 240 x C) -> float32 (T, C, resolution, resolution).

    ``source``: a folder of per-step files (sorted by name), one file holding (T, 240, 240, C), an array of
    that shape, or a list of (240, 240, C) arrays. Channels-first (C, 240, 240) steps are accepted too.
    """
    if isinstance(source, (str, os.PathLike)):
        path = Path(source)
        if path.is_dir():
            files = sorted(
                f
                for f in glob.glob(os.path.join(glob.escape(str(path)), "*"))
                if Path(f).suffix in (".npy", ".npz", ".pt", ".pth")
            )
            if not files:
                raise FileNotFoundError(f"{path}: no per-step map files (.npy / .npz / .pt)")
            steps = [_load_array(Path(f)) for f in files]
            arr = np.stack(steps)
        else:
            arr = _load_array(path)
    elif isinstance(source, np.ndarray):
        arr = source
    else:
        arr = np.stack([np.asarray(s) for s in source])
    arr = np.asarray(arr, dtype=np.float32)
    if arr.ndim == 3:
        arr = arr[None]
    if arr.ndim != 4:
        raise ValueError(f"precomputed maps: expected (T, 240, 240, C) or (T, C, 240, 240), got {arr.shape}")
    if arr.shape[1] == arr.shape[2] and arr.shape[3] != arr.shape[1]:
        arr = arr.transpose(0, 3, 1, 2)  # (T, H, W, C) -> (T, C, H, W)
    size = arr.shape[-1]
    if arr.shape[-2] != size or size % resolution:
        raise ValueError(f"precomputed maps: spatial size {arr.shape[-2:]} is not a multiple of {resolution}")
    pool = size // resolution
    t, c = arr.shape[:2]
    return arr.reshape(t, c, resolution, pool, resolution, pool).mean(axis=(3, 5)).astype(np.float32)
