"""Floor plans of the synthetic world.

A box-shaped room on the 0.25 m grid, furniture (receptacles) along the walls or free-standing, the reachable
grid points, the object classes of the room, an optional desk lamp and the wall / floor colours.

A floor plan is static: what moves during an episode (objects, the agent, open / on states) lives in
``liam_hf.synthetic.world.World``. ``floor_plan_to_json`` / ``floor_plan_from_json`` write and read it
exactly (floats round-trip through JSON), so an environment rebuilds the generator's room from the dataset.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from liam_hf.data.maps import STEP_M
from liam_hf.synthetic.catalogue import FURNITURE, INSIDE_Y, OBJECT_POOLS, ROOMS, fmt_id, hsv

#: The file of a floor plan in the dataset's ``layouts/`` folder, beside ALFRED's ``FloorPlanN-layout.npy``.
SYNTHETIC_FILE = "FloorPlan{number}-synthetic.json"

Cells = tuple[int, int, int, int]
Rect = tuple[float, float, float, float]


@dataclass
class Receptacle:
    """A piece of furniture: where it stands, how it looks, and the surface objects go on (or in)."""

    cls: str
    oid: str
    kind: str  # "surface", "inside" (openable), "sink", "lamp" (floor lamp) or "free" (free-standing)
    cells: Cells  # i0, i1, j0, j1 (inclusive grid points it blocks)
    footprint: Rect  # x0, x1, z0, z1
    height: float
    front: str  # the face toward the room ("+x", "-x", "+z", "-z", or "" when free-standing)
    color: tuple[int, int, int]
    surface: tuple[float, float, float, float, float] = (0, 0, 0, 0, 0)  # x0, x1, z0, z1, y where things go
    extra_ids: dict[str, str] = field(default_factory=dict)  # the "faucet" id of a sink

    @property
    def openable(self) -> bool:
        """Whether things go inside this receptacle (it opens and closes)."""
        return self.kind == "inside"


@dataclass
class FloorPlan:
    """A room: size and origin on the grid, its receptacles, reachable points, classes, lamp and palette."""

    number: int
    room: str
    nx: int
    nz: int
    ox: float
    oz: float
    receptacles: list[Receptacle]
    reachable: set[tuple[int, int]]
    object_classes: list[str]
    lamp_host: str | None  # receptacle oid carrying the DeskLamp
    lamp_id: str | None
    lamp_pos: tuple[float, float, float] | None
    palette: dict[str, tuple[int, int, int]]
    cache: dict = field(default_factory=dict, repr=False, compare=False)  # memoised goal states and plans

    def xz(self, i: int, j: int) -> tuple[float, float]:
        """World (x, z) of grid point (i, j), rounded to the centimetre as ALFRED's positions are."""
        return (round(self.ox + STEP_M * i, 2), round(self.oz + STEP_M * j, 2))

    @property
    def bounds(self) -> Rect:
        """The walls: x0, x1, z0, z1."""
        return (self.ox - STEP_M, self.ox + STEP_M * self.nx, self.oz - STEP_M, self.oz + STEP_M * self.nz)

    def recep(self, oid: str) -> Receptacle:
        """The receptacle with this object id (KeyError when there is none)."""
        for r in self.receptacles:
            if r.oid == oid:
                return r
        raise KeyError(oid)


# --- layout -------------------------------------------------------------------------------------------


def _try_cells(
    rng: np.random.Generator, kind: str, length: int, depth: int, nx: int, nz: int
) -> tuple[Cells, str]:
    """Cells of one placement attempt (along a random wall, or free-standing inside the room) and the wall."""
    if kind == "free":
        li, lj = (length, depth) if rng.random() < 0.5 else (depth, length)
        i0 = int(rng.integers(3, max(4, nx - li - 3)))
        j0 = int(rng.integers(3, max(4, nz - lj - 3)))
        return (i0, i0 + li - 1, j0, j0 + lj - 1), ""
    wall = ("+x", "-x", "+z", "-z")[int(rng.integers(4))]
    if wall in ("+z", "-z"):
        li, lj = length, depth
        i0 = int(rng.integers(0, nx - li + 1))
        j0 = 0 if wall == "-z" else nz - lj
    else:
        li, lj = depth, length
        j0 = int(rng.integers(0, nz - lj + 1))
        i0 = 0 if wall == "-x" else nx - li
    return (i0, i0 + li - 1, j0, j0 + lj - 1), wall


def _place(rng: np.random.Generator, cls: str, reserved: np.ndarray) -> tuple[Cells, str] | None:
    """Up to 60 attempts to find free cells for a piece of furniture; None when it does not fit."""
    nx, nz = reserved.shape
    (lmin, lmax), depth, _, kind, _ = FURNITURE[cls]
    for _ in range(60):
        length = int(rng.integers(lmin, lmax + 1))
        (i0, i1, j0, j1), wall = _try_cells(rng, kind, length, depth, nx, nz)
        if i1 >= nx or j1 >= nz or i0 < 0 or j0 < 0:
            continue
        pad = 1 if kind == "free" else 0
        if reserved[max(0, i0 - pad) : i1 + 1 + pad, max(0, j0 - pad) : j1 + 1 + pad].any():
            continue
        return (i0, i1, j0, j1), wall
    return None


def _receptacle(cls: str, cells: Cells, wall: str, ox: float, oz: float, nx: int, nz: int) -> Receptacle:
    """The receptacle standing on ``cells`` (against ``wall``, or free-standing when it is "")."""
    _, _, height, kind, color = FURNITURE[cls]
    i0, i1, j0, j1 = cells
    xmin, xmax, zmin, zmax = ox - STEP_M, ox + STEP_M * nx, oz - STEP_M, oz + STEP_M * nz
    x0 = xmin if (wall == "-x") else ox + STEP_M * i0 - STEP_M / 2
    x1 = xmax if (wall == "+x") else ox + STEP_M * i1 + STEP_M / 2
    z0 = zmin if (wall == "-z") else oz + STEP_M * j0 - STEP_M / 2
    z1 = zmax if (wall == "+z") else oz + STEP_M * j1 + STEP_M / 2
    # The face toward the room is the one opposite the wall.
    front = {"+x": "-x", "-x": "+x", "+z": "-z", "-z": "+z", "": ""}[wall]
    cx, cz = (x0 + x1) / 2, (z0 + z1) / 2
    oid = fmt_id(cls, cx, 0.0 if cls != "Microwave" else 0.9, cz)
    m = 0.06
    surface = (x0 + m, x1 - m, z0 + m, z1 - m, height)
    if kind == "inside":
        surface = (x0 + 0.08, x1 - 0.08, z0 + 0.08, z1 - 0.08, INSIDE_Y[cls])
    rec = Receptacle(cls, oid, kind, cells, (x0, x1, z0, z1), height, front, color, surface)
    if kind == "sink":
        rec.oid = oid + "|SinkBasin"
        rec.extra_ids["faucet"] = fmt_id("Faucet", cx, height + 0.25, cz)
    return rec


def _largest_component(free: np.ndarray) -> set[tuple[int, int]]:
    """The largest 4-connected component of free grid points (the first found among equals)."""
    nx, nz = free.shape
    seen: set[tuple[int, int]] = set()
    best: set[tuple[int, int]] = set()
    for i in range(nx):
        for j in range(nz):
            if not free[i, j] or (i, j) in seen:
                continue
            comp = {(i, j)}
            dq = deque([(i, j)])
            seen.add((i, j))
            while dq:
                a, b = dq.popleft()
                for da, db in ((1, 0), (-1, 0), (0, 1), (0, -1)):
                    c = (a + da, b + db)
                    if 0 <= c[0] < nx and 0 <= c[1] < nz and free[c] and c not in seen:
                        seen.add(c)
                        comp.add(c)
                        dq.append(c)
            if len(comp) > len(best):
                best = comp
    return best


def _palette(rng: np.random.Generator) -> dict[str, tuple[int, int, int]]:
    """Wall colours per face and the two floor checker colours, around one random hue."""
    hue = float(rng.random())
    return {
        "+z": hsv(hue, 0.25, 0.85), "-z": hsv(hue + 0.25, 0.25, 0.78), "+x": hsv(hue + 0.5, 0.25, 0.82),
        "-x": hsv(hue + 0.75, 0.25, 0.74), "floor0": hsv(hue + 0.1, 0.3, 0.55),
        "floor1": hsv(hue + 0.1, 0.3, 0.45),
    }  # fmt: skip


def corner_spot(rec: Receptacle) -> tuple[float, float]:
    """A spot at the back corner of a surface (where a desk lamp stands, and a sink's faucet)."""
    x0, x1, z0, z1, _ = rec.surface
    back = {"+x": (x0 + 0.1, None), "-x": (x1 - 0.1, None), "+z": (None, z0 + 0.1), "-z": (None, z1 - 0.1)}
    bx, bz = back.get(rec.front, (None, None))
    x = bx if bx is not None else x0 + 0.12
    z = bz if bz is not None else z0 + 0.12
    return x, z


def _add_lamp(rng: np.random.Generator, fp: FloorPlan) -> bool:
    """Living rooms and bedrooms get a desk lamp on a side table, desk or dresser; False when none fits."""
    hosts = [r for r in fp.receptacles if r.cls in ("SideTable", "Desk", "Dresser")]
    if not hosts:
        return False
    host = hosts[int(rng.integers(len(hosts)))]
    sy = host.surface[4]
    lx, lz = corner_spot(host)
    fp.lamp_host, fp.lamp_pos = host.oid, (lx, sy, lz)
    fp.lamp_id = fmt_id("DeskLamp", lx, sy, lz)
    return True


def _layout(rng: np.random.Generator, room: str, number: int) -> FloorPlan | None:
    """One attempt at a room of the given kind; None when a required piece of furniture does not fit."""
    from liam_hf.synthetic.planner import box_target, goal_states  # the planner checks the layout

    required, optional, (lo, hi) = ROOMS[room]
    nx, nz = int(rng.integers(lo, hi + 1)), int(rng.integers(lo, hi + 1))
    ox = STEP_M * int(rng.integers(-12, 2))
    oz = STEP_M * int(rng.integers(-12, 2))
    n_opt = int(rng.integers(1, 3))
    names = list(required) + [optional[k] for k in rng.choice(len(optional), size=n_opt, replace=False)]
    blocked = np.zeros((nx, nz), dtype=bool)
    reserved = np.zeros((nx, nz), dtype=bool)  # furniture plus a one-point walkway around free-standing ones
    receptacles: list[Receptacle] = []
    for cls in names:
        placed = _place(rng, cls, reserved)
        if placed is None:
            continue
        (i0, i1, j0, j1), wall = placed
        blocked[i0 : i1 + 1, j0 : j1 + 1] = True
        reserved[i0 : i1 + 1, j0 : j1 + 1] = True
        if wall == "":
            reserved[max(0, i0 - 1) : i1 + 2, max(0, j0 - 1) : j1 + 2] = True
        receptacles.append(_receptacle(cls, placed[0], wall, ox, oz, nx, nz))
    reachable = _largest_component(~blocked)
    if not set(required) <= {r.cls for r in receptacles}:
        return None
    pool = OBJECT_POOLS[room]
    k = min(len(pool), int(rng.integers(12, 17)))
    classes = [pool[t] for t in sorted(rng.choice(len(pool), size=k, replace=False))]
    palette = _palette(rng)
    fp = FloorPlan(number, room, nx, nz, ox, oz, receptacles, reachable, classes, None, None, None, palette)
    if room in ("living", "bedroom") and not _add_lamp(rng, fp):
        return None
    if len(reachable) < 20 or any(not goal_states(fp, box_target(r)) for r in receptacles):
        return None
    return fp


def make_floor_plan(rng: np.random.Generator, room: str, number: int) -> FloorPlan:
    """A random room of the given kind, retried until every receptacle can be reached and used."""
    for _ in range(200):
        fp = _layout(rng, room, number)
        if fp is not None:
            return fp
    raise RuntimeError(f"could not lay out a {room} for FloorPlan{number}")


# --- exact JSON form ------------------------------------------------------------------------------------


def floor_plan_to_json(fp: FloorPlan) -> dict[str, Any]:
    """Everything a floor plan holds (not its cache), JSON-ready.

    ``floor_plan_from_json`` inverts it exactly.
    """
    d = asdict(fp)
    d.pop("cache")
    d["reachable"] = sorted(list(p) for p in fp.reachable)
    return d


def floor_plan_from_json(d: Mapping[str, Any]) -> FloorPlan:
    """The floor plan written by ``floor_plan_to_json`` (tuples restored, so it compares equal)."""
    receptacles = [
        Receptacle(**{**r, **{k: tuple(r[k]) for k in ("cells", "footprint", "color", "surface")}})
        for r in d["receptacles"]
    ]
    lamp_pos = tuple(d["lamp_pos"]) if d["lamp_pos"] is not None else None
    return FloorPlan(
        d["number"], d["room"], d["nx"], d["nz"], d["ox"], d["oz"], receptacles,
        {(int(i), int(j)) for i, j in d["reachable"]}, list(d["object_classes"]), d["lamp_host"],
        d["lamp_id"], lamp_pos, {k: tuple(v) for k, v in d["palette"].items()},
    )  # fmt: skip
