"""Semantic maps from metadata (docs/design.md 4.2).

Poses, channels, causality, object channels, precomputed maps.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from liam_hf.data.maps import (
    CENTRE,
    GRID_CELLS,
    cast_rays,
    dead_reckon,
    floor_range,
    load_precomputed_maps,
    navigable_grid,
    semantic_maps,
    world_to_cells,
)

REAL = Path("/work/shared/alfred")


def room(actions: list[str], *, size: int = 17, rotation: float = 0.0, objects=None) -> dict:
    """A row: a square room of size x size reachable positions centred on the start (0, 0)."""
    r = (np.arange(size) - size // 2) * 0.25
    xs, zs = np.meshgrid(r, r)
    objects = objects or {"class": [], "x": [], "z": []}
    return {
        "actions": actions,
        "start_pose": {"x": 0.0, "z": 0.0, "rotation": rotation, "horizon": 30.0},
        "reachable_positions": {"x": xs.ravel().tolist(), "z": zs.ravel().tolist()},
        "object_positions": objects,
    }


WALK = [
    "MoveAhead_25",
    "MoveAhead_25",
    "RotateRight_90",
    "MoveAhead_25",
    "LookDown_15",
    "RotateLeft_90",
    "MoveAhead_25",
    "RotateLeft_90",
    "RotateLeft_90",
    "MoveAhead_25",
    "LookUp_15",
    "<<stop>>",
]


@pytest.fixture(scope="module")
def real_rows() -> list[dict]:
    if not (REAL / "json_2.1.0").is_dir():
        pytest.skip("real ALFRED annotations not present")
    from liam_hf.data.alfred import load_alfred

    ds = load_alfred(REAL, "valid_unseen", annotations="first")
    return [ds[i] for i in range(0, len(ds), 12)]


def test_shape_dtype_and_channels() -> None:
    m = semantic_maps(room(WALK), object_classes=("Apple", "Mug"))
    assert m.shape == (len(WALK), 6, 60, 60) and m.dtype == np.float32
    assert m.min() >= 0 and m.max() <= 1
    assert semantic_maps(room(WALK), resolution=240).shape == (len(WALK), 4, 240, 240)
    assert semantic_maps(room([])).shape == (0, 4, 60, 60)  # tests splits: no plan


def test_dead_reckoning_conventions() -> None:
    # rotation 0 faces +z, RotateRight turns towards +x, horizon > 0 looks down
    poses = dead_reckon({"x": 1.0, "z": 2.0, "rotation": 0, "horizon": 30}, WALK)
    assert poses[2].tolist() == [1.0, 2.5, 0, 30]
    assert poses[4].tolist() == [1.25, 2.5, 90, 30]
    assert poses[5, 3] == 45 and poses[-1, 3] == 30
    # in the map the start is the centre cell, the start heading +col, right = +row
    rows, cols = world_to_cells(poses[:, 0], poses[:, 1], {"x": 1.0, "z": 2.0, "rotation": 0})
    assert (rows[0], cols[0]) == (CENTRE, CENTRE) and (rows[2], cols[2]) == (CENTRE, CENTRE + 10)
    assert (rows[4], cols[4]) == (CENTRE + 5, CENTRE + 10)


def test_real_poses_stay_on_lattice(real_rows: list[dict]) -> None:
    for row in real_rows:
        poses = dead_reckon(row["start_pose"], row["actions"])
        q = poses[:, :2] / 0.25
        assert np.allclose(q, np.round(q), atol=1e-6)
        assert set(np.unique(poses[:, 2] % 90)) == {0.0}
        m = semantic_maps(row, resolution=240)
        assert m.shape[0] == len(row["actions"])


def test_one_blob_per_step_at_the_pose() -> None:
    m = semantic_maps(room(WALK), resolution=240)
    poses = dead_reckon(room(WALK)["start_pose"], WALK)
    rows, cols = world_to_cells(poses[:, 0], poses[:, 1], room(WALK)["start_pose"])
    for t in range(len(WALK)):
        on = np.argwhere(m[t, 2] > 0)
        assert len(on) == 25  # one 5 x 5 blob
        assert on.min(0).tolist() == [rows[t] - 2, cols[t] - 2] and on.max(0).tolist() == [
            rows[t] + 2,
            cols[t] + 2,
        ]
    pooled = semantic_maps(room(WALK))
    assert np.allclose(pooled[:, 2].sum(axis=(1, 2)), 25 / 16)


@pytest.mark.parametrize("channel", [0, 1, 3])
def test_cumulative_channels_never_shrink(channel: int) -> None:
    m = semantic_maps(room(WALK, size=11), resolution=240)
    assert m[:, channel].sum() > 0
    assert np.all(np.diff(m[:, channel], axis=0) >= 0)


def test_real_cumulative_channels_never_shrink(real_rows: list[dict]) -> None:
    for row in real_rows[:6]:
        m = semantic_maps(row)
        assert np.all(np.diff(m[:, [0, 1, 3]], axis=0) >= -1e-6)
        assert m[:, 1].sum() > 0


@pytest.mark.parametrize("k", [0, 3, 7])
def test_changing_actions_from_k_on_leaves_maps_up_to_k(k: int) -> None:
    base = semantic_maps(room(WALK), object_classes=("Apple",))
    other = WALK[:k] + ["RotateLeft_90", "MoveAhead_25", "MoveAhead_25", "LookDown_15"] + WALK[k + 4 :]
    changed = semantic_maps(room(other), object_classes=("Apple",))
    assert np.array_equal(base[: k + 1], changed[: k + 1])
    assert not np.array_equal(base, changed)


def test_explored_is_floor_in_view_only() -> None:
    m = semantic_maps(room(["<<stop>>"]), resolution=240)
    explored = np.argwhere(m[0, 1] > 0)
    near, far = floor_range(np.array([30.0]))
    dist = np.hypot(explored[:, 0] - CENTRE, explored[:, 1] - CENTRE) * 0.05
    assert explored[:, 1].min() > CENTRE  # only in front of the agent (heading +col)
    assert dist.min() >= near[0] - 0.05 and dist.max() <= far[0] + 0.05
    # a 60 degree cone: |row offset| <= tan(30) * col offset (+ a cell)
    assert np.all(np.abs(explored[:, 0] - CENTRE) <= np.tan(np.pi / 6) * (explored[:, 1] - CENTRE) + 1.5)
    nav = navigable_grid(room(["<<stop>>"])["reachable_positions"], room(["<<stop>>"])["start_pose"])
    assert nav[m[0, 1] > 0].all()
    assert not nav[m[0, 0] > 0].any()  # obstacles are where rays stopped, off the floor


def test_floor_range_formula() -> None:
    near, far = floor_range(np.array([30.0, 60.0, 0.0, -30.0]))
    assert np.allclose(near[:3], [1.55 / np.tan(np.pi / 3), 0.0, 1.55 / np.tan(np.pi / 6)])
    assert np.allclose(far[:3], [5.0, 1.55 / np.tan(np.pi / 6), 5.0])
    assert np.isinf(near[3])  # looking 30 degrees up: no floor in view


def test_object_channel_lights_only_after_in_view() -> None:
    # an apple 1.5 m behind the start; the agent turns round at step 2
    objects = {"class": ["Apple", "Mug"], "x": [0.0, 0.5], "z": [-1.5, 0.0]}
    acts = ["LookDown_15", "RotateRight_90", "RotateRight_90", "LookUp_15", "<<stop>>"]
    row = room(acts, objects=objects)
    m = semantic_maps(row, object_classes=("Apple", "Cabinet"), resolution=240)
    assert m.shape[1] == 6
    lit = m[:, 4].reshape(len(acts), -1).sum(1)
    assert lit[:3].sum() == 0 and np.all(lit[3:] > 0)  # pose of step 3 = after two right turns
    assert m[:, 5].sum() == 0  # no Cabinet in the row
    # the first step it lights is the first pose whose view holds the apple's cell
    poses = dead_reckon(row["start_pose"], acts)
    r, c = world_to_cells(poses[:, 0], poses[:, 1], row["start_pose"])
    nav = navigable_grid(row["reachable_positions"], row["start_pose"])
    _, _, visible = cast_rays(nav, r, c, (poses[:, 2] - 0) % 360, poses[:, 3])
    ar, ac = world_to_cells(np.array([0.0]), np.array([-1.5]), row["start_pose"])
    in_view = [int(ar[0] * GRID_CELLS + ac[0]) in set(v.tolist()) for v in visible]
    assert in_view.index(True) == 3


def test_start_rotation_orients_the_map() -> None:
    # the same walk from a start facing +x gives the same egocentric-start map
    a = semantic_maps(room(WALK, rotation=0))
    b = semantic_maps(room(WALK, rotation=90))
    assert np.array_equal(a, b)


def test_precomputed_maps_in_authors_format(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    steps = rng.random((3, 240, 240, 5)).astype(np.float32)
    for t in range(3):
        np.save(tmp_path / f"{t:03d}.npy", steps[t])
    expected = steps.transpose(0, 3, 1, 2).reshape(3, 5, 60, 4, 60, 4).mean(axis=(3, 5))
    out = load_precomputed_maps(tmp_path)
    assert out.shape == (3, 5, 60, 60) and out.dtype == np.float32
    assert np.allclose(out, expected, atol=1e-6)
    assert np.allclose(semantic_maps({"precomputed_maps": str(tmp_path)}), expected, atol=1e-6)
    assert np.allclose(load_precomputed_maps(list(steps)), expected, atol=1e-6)
