"""The state of the synthetic world during an episode and the rules of every action.

Shared by the expert that writes the dataset and by the environment.

A ``World`` holds the agent's grid pose and camera horizon, the movable things (objects and the desk lamp)
with the receptacle each stands on or in, what the agent holds, which receptacles are open, what is
switched on, the world's own randomness (where a put lands, seeded by the trial's ``scene.random_seed``)
and ALFRED's state changes: objects heated (in the microwave while it ran), cooled (in the
fridge when it was closed) and cleaned (in the sink basin while the faucet ran). Each action checks its
preconditions first and raises ``ActionFailed`` (naming the reason) before changing anything, so a failed
action leaves the world as it was.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from liam_hf.synthetic.catalogue import DEFAULT_SIZE, HORIZONS, SIZES, SLICEABLE, fmt_id
from liam_hf.synthetic.floorplan import FloorPlan, Receptacle
from liam_hf.synthetic.planner import DIRS, in_rect

#: Classes that can slice (ALFRED: a knife or a butter knife in hand).
SLICING_TOOLS = frozenset({"Knife", "ButterKnife"})
#: Receptacle classes whose ToggleObjectOn / Off works (besides the desk lamp and the sink's faucet).
TOGGLEABLE_RECEPTACLES = frozenset({"Microwave", "FloorLamp"})
#: Slices a sliced object falls into.
NUM_SLICES = 3


class ActionFailed(Exception):
    """An action whose preconditions do not hold; the world is unchanged. ``reason`` says why."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


@dataclass
class Thing:
    """A movable object (or the desk lamp) in an episode."""

    cls: str
    name: str
    pos: tuple[float, float, float]
    parent: str  # receptacle oid, or "held"
    oid: str
    rot: int = 0
    sliced: bool = False
    slices_left: int = 0
    pickupable: bool = True
    is_slice: bool = False

    def size(self) -> tuple[float, float, float]:
        """Width (x), height (y) and depth (z) in metres, at least 0.1 x 0.035 x 0.1 so it stays visible."""
        w, h, d = SIZES.get(self.cls, DEFAULT_SIZE)
        return max(w, 0.1), max(h, 0.035), max(d, 0.1)


def lamp_thing(fp: FloorPlan) -> Thing:
    """The floor plan's desk lamp as a thing (it stands on its host; it cannot be picked up)."""
    assert fp.lamp_pos is not None and fp.lamp_host is not None and fp.lamp_id is not None
    return Thing("DeskLamp", "DeskLamp", fp.lamp_pos, fp.lamp_host, fp.lamp_id, pickupable=False)


def parent_of(fp: FloorPlan, pos: Sequence[float]) -> Receptacle:
    """The receptacle a thing at ``pos`` stands on or in: its surface holds (x, z) at the surface height."""
    for rec in fp.receptacles:
        x0, x1, z0, z1, y = rec.surface
        if abs(y - pos[1]) < 1e-6 and in_rect(pos[0], pos[2], (x0, x1, z0, z1), 1e-6):
            return rec
    raise ValueError(f"no receptacle of FloorPlan{fp.number} holds a thing at {tuple(pos)}")


def things_from_poses(fp: FloorPlan, object_poses: Sequence[Mapping[str, Any]]) -> list[Thing]:
    """The things of a trial from its ``scene.object_poses`` (ALFRED's record of where objects start)."""
    things = []
    for pose in object_poses:
        name = pose["objectName"]
        p = pose["position"]
        pos = (p["x"], p["y"], p["z"])
        cls = name.split("_")[0]
        things.append(
            Thing(cls, name, pos, parent_of(fp, pos).oid, fmt_id(cls, *pos), rot=int(pose["rotation"]["y"]))
        )
    if fp.lamp_id is not None:
        things.append(lamp_thing(fp))
    return things


@dataclass
class World:
    """What changes during an episode in a floor plan (see the module docstring)."""

    fp: FloorPlan
    things: list[Thing]
    state: tuple[int, int, int]  # grid point (i, j) and rotation in quarter turns
    rng: np.random.Generator  # where puts land (2 draws per put)
    horizon: int = 30
    held: Thing | None = None
    opened: set[str] = field(default_factory=set)
    on: set[str] = field(default_factory=set)
    heated: set[str] = field(default_factory=set)
    cooled: set[str] = field(default_factory=set)
    cleaned: set[str] = field(default_factory=set)

    # -- the agent --
    @property
    def position(self) -> tuple[float, float]:
        """The agent's world (x, z)."""
        return self.fp.xz(self.state[0], self.state[1])

    def move_ahead(self) -> None:
        """One grid step along the heading (fails when the point ahead is not reachable)."""
        i, j, r = self.state
        di, dj = DIRS[r]
        if (i + di, j + dj) not in self.fp.reachable:
            raise ActionFailed("blocked: the grid point ahead is not reachable")
        self.state = (i + di, j + dj, r)

    def rotate(self, quarters: int) -> None:
        """Turn by quarter turns (+1 right, -1 left)."""
        i, j, r = self.state
        self.state = (i, j, (r + quarters) % 4)

    def look(self, degrees: int) -> None:
        """Tilt the camera (+ down), within HORIZONS."""
        hz = self.horizon + degrees
        if not HORIZONS[0] <= hz <= HORIZONS[-1]:
            raise ActionFailed(f"the camera horizon stays within [{HORIZONS[0]}, {HORIZONS[-1]}] degrees")
        self.horizon = hz

    # -- receptacles --
    def inside(self, oid: str) -> list[Thing]:
        """Things standing on or in the receptacle ``oid``."""
        return [t for t in self.things if t.parent == oid]

    def hidden(self, t: Thing) -> bool:
        """True for a thing inside a closed receptacle (or in the hand)."""
        if t.parent == "held":
            return True
        rec = self.fp.recep(t.parent)
        return rec.openable and rec.oid not in self.opened

    def open(self, rec: Receptacle) -> None:
        """Open an openable receptacle."""
        if not rec.openable:
            raise ActionFailed(f"{rec.cls} cannot be opened")
        if rec.oid in self.opened:
            raise ActionFailed(f"{rec.cls} is already open")
        self.opened.add(rec.oid)

    def close(self, rec: Receptacle) -> None:
        """Close an open receptacle; what is in a fridge when it closes is cooled."""
        if not rec.openable:
            raise ActionFailed(f"{rec.cls} cannot be closed")
        if rec.oid not in self.opened:
            raise ActionFailed(f"{rec.cls} is already closed")
        self.opened.discard(rec.oid)
        if rec.cls == "Fridge":
            self.cooled.update(t.oid for t in self.inside(rec.oid))

    def toggle(self, oid: str, on: bool) -> None:
        """Switch a microwave, lamp or faucet on / off; running ones heat or clean what they hold."""
        if on == (oid in self.on):
            raise ActionFailed(f"{oid.split('|')[0]} is already {'on' if on else 'off'}")
        (self.on.add if on else self.on.discard)(oid)
        if not on:
            return
        if oid.startswith("Microwave|"):
            self.heated.update(t.oid for t in self.inside(oid))
        for rec in self.fp.receptacles:
            if rec.extra_ids.get("faucet") == oid:
                self.cleaned.update(t.oid for t in self.inside(rec.oid))

    # -- objects --
    def pickup(self, t: Thing, slice_id: str | None = None) -> None:
        """Take a thing into the hand (a slice of it, named ``slice_id``, when it is sliced)."""
        if self.held is not None:
            raise ActionFailed(f"the hand already holds {self.held.cls}")
        if not t.pickupable:
            raise ActionFailed(f"{t.cls} cannot be picked up")
        if t.sliced:
            if t.slices_left <= 0:
                raise ActionFailed(f"no slice of {t.cls} is left")
            t.slices_left -= 1
            self.held = Thing(t.cls, t.name, t.pos, "held", slice_id or t.oid, is_slice=True)
            return
        t.parent = "held"
        self.held = t

    def slice(self, t: Thing) -> None:
        """Slice a sliceable thing with the knife in the hand."""
        held = self.held.cls if self.held is not None else None
        if held not in SLICING_TOOLS:
            raise ActionFailed(f"slicing needs a knife in the hand, it holds {held or 'nothing'}")
        if t.cls not in SLICEABLE or t.sliced or t.is_slice:
            raise ActionFailed(f"{t.cls} cannot be sliced")
        t.sliced, t.slices_left = True, NUM_SLICES

    def next_slice_id(self, t: Thing) -> str:
        """The object id of the next slice picked from a sliced thing (ALFRED: ``...|AppleSliced_1``)."""
        return t.oid + f"|{t.cls}Sliced_{NUM_SLICES + 1 - t.slices_left}"

    def check_put(self, rec: Receptacle) -> Thing:
        """The held thing, if it can be put on / in ``rec`` now (ActionFailed otherwise)."""
        if self.held is None:
            raise ActionFailed("the hand is empty")
        if rec.kind == "lamp":
            raise ActionFailed(f"nothing can be put on a {rec.cls}")
        if rec.openable and rec.oid not in self.opened:
            raise ActionFailed(f"{rec.cls} is closed")
        return self.held

    def put(self, rec: Receptacle) -> None:
        """Put the held thing on / in ``rec``, at ``place_spot``."""
        t = self.check_put(rec)
        t.pos = self.place_spot(rec)
        t.parent = rec.oid
        if not any(t is o for o in self.things):
            self.things.append(t)
        self.held = None

    def place_spot(self, rec: Receptacle) -> tuple[float, float, float]:
        """Where a put lands.

        On the receptacle, straight in front of the agent, clear of other things, jittered by up to 2 cm (two
        draws of the world's rng).
        """
        x, z = self.position
        sx0, sx1, sz0, sz1, sy = rec.surface
        di, dj = DIRS[self.state[2]]
        others = self.inside(rec.oid)
        best = None
        hx, hz = _ray_hit(x, z, di, dj, rec.footprint)
        for depth in (0.2, 0.3, 0.12, 0.4):
            for lat in (0.0, 0.12, -0.12, 0.22, -0.22):
                px = float(np.clip(hx + di * depth + dj * lat, sx0 + 0.05, sx1 - 0.05))
                pz = float(np.clip(hz + dj * depth - di * lat, sz0 + 0.05, sz1 - 0.05))
                if all(math.hypot(px - o.pos[0], pz - o.pos[2]) > 0.2 for o in others):
                    best = (px, pz)
                    break
            if best:
                break
        if best is None:
            best = (float(np.clip(x + di, sx0, sx1)), float(np.clip(z + dj, sz0, sz1)))
        jitter = self.rng.uniform(-0.02, 0.02, size=2)
        return (round(best[0] + float(jitter[0]), 4), round(sy, 4), round(best[1] + float(jitter[1]), 4))


#: How each navigation action (by its discrete ALFRED name) changes the world.
NAVIGATION: dict[str, Callable[[World], None]] = {
    "MoveAhead_25": World.move_ahead,
    "RotateLeft_90": lambda w: w.rotate(-1),
    "RotateRight_90": lambda w: w.rotate(1),
    "LookDown_15": lambda w: w.look(15),
    "LookUp_15": lambda w: w.look(-15),
}


def _ray_hit(
    x: float, z: float, di: int, dj: int, rect: tuple[float, float, float, float]
) -> tuple[float, float]:
    """Where a ray along a grid direction first enters a rectangle (clamped when it misses)."""
    x0, x1, z0, z1 = rect
    if di > 0:
        return x0, float(np.clip(z, z0, z1))
    if di < 0:
        return x1, float(np.clip(z, z0, z1))
    if dj > 0:
        return float(np.clip(x, x0, x1)), z0
    return float(np.clip(x, x0, x1)), z1
