"""The semantic map of an episode, one step at a time.

Rasterised by ``liam_hf.data.maps`` exactly as ``semantic_maps`` rasterises a recorded row, so closed-loop
inputs equal the training inputs.

``semantic_maps`` computes all steps of a row at once from dead-reckoned poses (expert actions never fail);
an environment knows the true pose after each action (a blocked move leaves it in place), so this class
takes the poses as they come and keeps what has been seen so far: map ``t`` here equals map ``t`` of
``semantic_maps`` for the same poses (tested on every expert trajectory).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from liam_hf.data.maps import GRID_CELLS, NUM_BASE_CHANNELS, cast_rays, navigable_grid, world_to_cells


def _blobs(x: Sequence[float], z: Sequence[float], start_pose: Mapping[str, float]) -> np.ndarray:
    """Boolean (240, 240): the 5 x 5-cell squares around world points, stamped as the maps stamp them."""
    return navigable_grid({"x": list(x), "z": list(z)}, start_pose)


class EpisodeMap:
    """What the agent has seen so far in one episode, as the (C, R, R) float32 map of ``semantic_maps``.

    ``geometry`` holds the row fields the maps are made from: ``start_pose`` {x, z, rotation, horizon},
    ``reachable_positions`` {x, z} and ``object_positions`` {class, x, z} (as ``load_alfred`` reads them).
    """

    def __init__(
        self, geometry: Mapping[str, Any], object_classes: Sequence[str] = (), resolution: int = 60
    ) -> None:
        if GRID_CELLS % resolution:
            raise ValueError(f"resolution must divide {GRID_CELLS}, got {resolution}")
        self.start = geometry["start_pose"]
        self.resolution = resolution
        self.nav = navigable_grid(geometry["reachable_positions"], self.start)
        # obstacles, explored floor, object-visible cells
        self.seen = np.zeros((3, GRID_CELLS * GRID_CELLS), dtype=bool)
        self.past = np.zeros((GRID_CELLS, GRID_CELLS), dtype=bool)
        self.poses: set[tuple[int, int, int, int]] = set()
        objs = geometry.get("object_positions") or {"class": [], "x": [], "z": []}
        cls = np.asarray(objs["class"], dtype=object)
        rows, cols = world_to_cells(np.asarray(objs["x"]), np.asarray(objs["z"]), self.start)
        inb = (rows >= 0) & (rows < GRID_CELLS) & (cols >= 0) & (cols < GRID_CELLS)
        # per class: (flat cells of its objects, their x, their z), and the blobs of those seen so far
        self.objects = []
        for name in object_classes:
            sel = np.nonzero((cls == name) & inb)[0] if len(cls) else np.zeros(0, dtype=np.int64)
            xs, zs = np.asarray(objs["x"])[sel], np.asarray(objs["z"])[sel]
            self.objects.append((rows[sel] * GRID_CELLS + cols[sel], xs, zs, np.zeros(len(sel), dtype=bool)))
        self.object_grids = np.zeros((len(self.objects), GRID_CELLS, GRID_CELLS), dtype=bool)

    def _pool(self, grid: np.ndarray) -> np.ndarray:
        """(240, 240) bool -> (R, R) float32 share of each block's cells that are set (exact: k / pool^2)."""
        pool, r = GRID_CELLS // self.resolution, self.resolution
        rows = grid.reshape(r, pool, GRID_CELLS).sum(1, dtype=np.int32)
        counts = rows.reshape(r, r, pool).sum(2, dtype=np.int32)
        return (counts / np.float32(pool * pool)).astype(np.float32)

    def observe(self, x: float, z: float, rotation: float, horizon: float) -> np.ndarray:
        """Add the view from a pose (world x, z, rotation and horizon in degrees); returns the map now."""
        row, col = world_to_cells(np.array([x]), np.array([z]), self.start)
        heading = np.array([(rotation - float(self.start["rotation"])) % 360.0])
        key = (int(row[0]), int(col[0]), int(np.rint(heading[0])), int(np.rint(horizon * 10)))
        if key not in self.poses:
            self.poses.add(key)
            explored, obstacles, visible = cast_rays(self.nav, row, col, heading, np.array([float(horizon)]))
            self.seen[0, obstacles[0]] = True
            self.seen[1, explored[0]] = True
            self.seen[2, visible[0]] = True
            self._update_objects()
        current = _blobs([x], [z], self.start)
        self.past |= current
        out = np.zeros((NUM_BASE_CHANNELS + len(self.objects), self.resolution, self.resolution), np.float32)
        out[0] = self._pool(self.seen[0].reshape(GRID_CELLS, GRID_CELLS))
        out[1] = self._pool(self.seen[1].reshape(GRID_CELLS, GRID_CELLS))
        out[2] = self._pool(current)
        out[3] = self._pool(self.past)
        for k in range(len(self.objects)):
            out[NUM_BASE_CHANNELS + k] = self._pool(self.object_grids[k])
        return out

    def _update_objects(self) -> None:
        """Stamp the objects whose cell has just come into view into their class's channel."""
        for k, (cells, xs, zs, stamped) in enumerate(self.objects):
            new = self.seen[2, cells] & ~stamped
            if new.any():
                stamped |= new
                self.object_grids[k] |= _blobs(xs[new], zs[new], self.start)
