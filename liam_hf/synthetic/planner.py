"""The expert's planner.

Targets (a receptacle or an object on one), the poses from which a target can be used, shortest navigation on
the grid that keeps the target in view, and the camera horizon that centres it.

Poses are grid states (i, j, r): grid point (i, j) and rotation r in quarter turns (0 faces +z, 1 faces +x).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import TYPE_CHECKING

from liam_hf.synthetic.catalogue import HORIZONS, INSIDE_Y

if TYPE_CHECKING:
    from liam_hf.synthetic.floorplan import FloorPlan, Receptacle

DIRS = ((0, 1), (1, 0), (0, -1), (-1, 0))  # rotation 0, 90, 180, 270 -> (di, dj)


@dataclass
class Target:
    """Something the expert goes to: a receptacle (box) or an object on one (point)."""

    kind: str  # "box" (a receptacle) or "point" (an object)
    footprint: tuple[float, float, float, float]
    aim: tuple[float, float, float]  # point to look at
    parent: str | None = None  # oid of the receptacle under a point target
    tall: bool = False
    facing: int | None = None  # required rotation (0-3) to face the receptacle's front, if any


def box_target(rec: Receptacle) -> Target:
    """A receptacle as a target: its footprint, aimed at its surface (or its inside)."""
    x0, x1, z0, z1 = rec.footprint
    if rec.kind == "inside":
        aim_y = INSIDE_Y[rec.cls] + 0.15
    else:
        aim_y = rec.surface[4]
    facing = FACING.get(rec.front) if rec.kind in ("inside", "sink") else None
    return Target(
        "box", rec.footprint, ((x0 + x1) / 2, aim_y, (z0 + z1) / 2), rec.oid, rec.height > 1.2, facing
    )


# The rotation that looks at a face: a face toward -z is seen facing +z (rotation 0), and so on.
FACING = {"-z": 0, "-x": 1, "+z": 2, "+x": 3}


def point_target(fp: FloorPlan, pos: tuple[float, float, float], parent: str) -> Target:
    """An object at ``pos`` on / in the receptacle ``parent`` as a target."""
    rec = fp.recep(parent)
    facing = FACING.get(rec.front) if rec.kind == "inside" else None
    return Target("point", rec.footprint, pos, parent, facing=facing)


def in_rect(x: float, z: float, rect: tuple[float, float, float, float], eps: float = 1e-6) -> bool:
    """True when (x, z) lies in the rectangle x0, x1, z0, z1 (with a tolerance)."""
    return rect[0] - eps <= x <= rect[1] + eps and rect[2] - eps <= z <= rect[3] + eps


def _first_blocked(
    fp: FloorPlan, i: int, j: int, r: int, limit: int = 6
) -> tuple[int, tuple[float, float]] | None:
    di, dj = DIRS[r]
    for k in range(1, limit + 1):
        a, b = i + di * k, j + dj * k
        if (a, b) not in fp.reachable:
            return k, fp.xz(a, b)
    return None


def _target_key(t: Target) -> tuple:
    return (t.kind, t.footprint, t.aim, t.parent, t.tall, t.facing)


def goal_states(fp: FloorPlan, t: Target) -> list[tuple[int, int, int]]:
    """Poses (i, j, r) from which the target is right in front, close enough to use."""
    key = ("goals", _target_key(t))
    if key not in fp.cache:
        fp.cache[key] = _compute_goal_states(fp, t)
    return fp.cache[key]


def _compute_goal_states(fp: FloorPlan, t: Target) -> list[tuple[int, int, int]]:
    goals = []
    for i, j in sorted(fp.reachable):
        x, z = fp.xz(i, j)
        for r in range(4):
            if t.facing is not None and r != t.facing:
                continue
            hit = _first_blocked(fp, i, j, r)
            if hit is None:
                continue
            k, (hx, hz) = hit
            if t.kind == "box":
                if (k == 2 or (t.tall and k == 3)) and in_rect(hx, hz, t.footprint, 0.01):
                    goals.append((i, j, r))
            else:
                if not in_rect(hx, hz, t.footprint, 0.01) or k > 2:
                    continue
                ang = math.radians(90 * r)
                dx, dz = t.aim[0] - x, t.aim[2] - z
                fwd = dx * math.sin(ang) + dz * math.cos(ang)
                lat = dx * math.cos(ang) - dz * math.sin(ang)
                if 0.35 <= fwd <= 1.3 and abs(lat) <= 0.42 * fwd:
                    goals.append((i, j, r))
    return goals


def bearing_cost(fp: FloorPlan, i: int, j: int, r: int, aim: tuple[float, float, float]) -> float:
    """How far (radians) the aim point is off the heading of pose (i, j, r)."""
    x, z = fp.xz(i, j)
    dx, dz = aim[0] - x, aim[2] - z
    ang = math.radians(90 * r)
    fwd = dx * math.sin(ang) + dz * math.cos(ang)
    lat = dx * math.cos(ang) - dz * math.sin(ang)
    return abs(math.atan2(lat, fwd))


def plan_navigation(
    fp: FloorPlan, start: tuple[int, int, int], target: Target
) -> tuple[list[str], tuple[int, int, int]] | None:
    """Shortest MoveAhead / RotateLeft / RotateRight path to a pose that faces the target.

    Ties between shortest paths go to the action that leaves the agent facing the target most
    directly, so the expert turns toward what it sees and walks while the target is ahead.
    """
    key = ("plan", start, _target_key(target))
    if key not in fp.cache:
        fp.cache[key] = _plan_navigation(fp, start, target)
    return fp.cache[key]


def _plan_navigation(
    fp: FloorPlan, start: tuple[int, int, int], target: Target
) -> tuple[list[str], tuple[int, int, int]] | None:
    goals = goal_states(fp, target)
    if not goals:
        return None
    dist: dict[tuple[int, int, int], int] = {g: 0 for g in goals}
    dq = deque(goals)
    while dq:
        s = dq.popleft()
        i, j, r = s
        di, dj = DIRS[r]
        preds = [((i - di, j - dj, r)), (i, j, (r + 1) % 4), (i, j, (r - 1) % 4)]
        for p in preds:
            if (p[0], p[1]) in fp.reachable and p not in dist:
                dist[p] = dist[s] + 1
                dq.append(p)
    if start not in dist:
        return None

    def successors(s: tuple[int, int, int]) -> list[tuple[str, tuple[int, int, int]]]:
        i, j, r = s
        di, dj = DIRS[r]
        options = [
            ("MoveAhead", (i + di, j + dj, r)),
            ("RotateLeft", (i, j, (r - 1) % 4)),
            ("RotateRight", (i, j, (r + 1) % 4)),
        ]
        return [(n, t) for n, t in options if dist.get(t, 1 << 30) == dist[s] - 1]

    # Among shortest paths, fewest steps with the target out of view (more than 30 degrees off).
    unseen: dict[tuple[int, int, int], int] = {}
    for s in sorted(dist, key=lambda s: (dist[s], s)):
        pen = int(bearing_cost(fp, *s, target.aim) > math.radians(30))
        unseen[s] = 0 if dist[s] == 0 else pen + min(unseen[t] for _, t in successors(s))
    actions: list[str] = []
    s = start
    while dist[s] > 0:
        best = None
        for rank, (name, nxt) in enumerate(successors(s)):
            score = (unseen[nxt], round(bearing_cost(fp, *nxt, target.aim), 6), rank)
            if best is None or score < best[0]:
                best = (score, name, nxt)
        assert best is not None
        actions.append(best[1])
        s = best[2]
    return actions, s


def best_horizon(fp: FloorPlan, state: tuple[int, int, int], aim: tuple[float, float, float]) -> int:
    """The camera horizon (of HORIZONS) that looks most directly at the aim point."""
    x, z = fp.xz(state[0], state[1])
    d = max(0.05, math.hypot(aim[0] - x, aim[2] - z))
    pitch = math.degrees(math.atan2(1.55 - aim[1], d))
    return min(HORIZONS, key=lambda h: (abs(h - pitch), h))


def turn_word(actions: list[str], fp: FloorPlan, start: tuple[int, int, int], target: Target) -> str:
    """How the navigation step starts, for its instruction.

    The turns before the first step ahead ("left", "right", "behind" for two turns), "ahead" when it walks off
    straight away.
    """
    lead = []
    for a in actions:
        if a == "MoveAhead":
            break
        lead.append(a)
    if len(lead) >= 2:
        return "behind"
    if lead:
        return "left" if lead[0] == "RotateLeft" else "right"
    if not actions:  # already there: say where the target is
        bearing = bearing_cost(fp, *start, target.aim)
        return "ahead" if bearing < math.radians(40) else "behind"
    return "ahead"
