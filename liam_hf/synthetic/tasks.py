"""ALFRED's task types in the synthetic world.

How a trial is set up, the expert's solution (one function per task type) and the goal conditions that say
whether an episode solved it (as ALFRED's ``goal_conditions_met``: conditions met out of a total; success when
all are met).

Conditions per task type (``pddl`` is the trial's ``pddl_params``; "the object" is any object of
``object_target``, a slice of it when ``object_sliced``; "the receptacle" any of class ``parent_target``):

* pick_and_place_simple: the object is in / on the receptacle (+1 when sliced: the object was sliced).
* pick_two_obj_and_place: two objects of the class are in / on one receptacle of the class (counts 0-2).
* look_at_obj_in_light: a lamp of class ``toggle_target`` is on; the agent holds the object.
* pick_heat_then_place_in_recep: the object is in / on the receptacle; an object of the class was heated
  (in the microwave while it ran); one object is both. Cool (in the fridge when it was closed) and clean
  (in the sink basin while the faucet ran) the same way.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from liam_hf.synthetic.catalogue import CLEANABLE, COOLABLE, DEFAULT_SIZE, HEATABLE, SIZES, SLICEABLE, fmt_id
from liam_hf.synthetic.expert import Episode, Retry, pddl_name
from liam_hf.synthetic.floorplan import FloorPlan, Receptacle
from liam_hf.synthetic.interact import resolve
from liam_hf.synthetic.language import pick
from liam_hf.synthetic.planner import box_target, point_target
from liam_hf.synthetic.rendering import faucet_box, recep_box, recep_boxes, thing_boxes
from liam_hf.synthetic.world import ActionFailed, Thing, World, lamp_thing

# --- set-up --------------------------------------------------------------------------------------------


def _spot_on(
    rec: Receptacle, size: tuple[float, float, float], rng: np.random.Generator, others: list[Thing]
) -> tuple[float, float, float] | None:
    """A random free spot on a receptacle's surface for an object of this size, None after 30 tries."""
    sx0, sx1, sz0, sz1, sy = rec.surface
    for _ in range(30):
        hx, hz = size[0] / 2, size[2] / 2
        if sx1 - sx0 < 2 * hx or sz1 - sz0 < 2 * hz:
            x, z = (sx0 + sx1) / 2, (sz0 + sz1) / 2
        else:
            x = float(rng.uniform(sx0 + hx, sx1 - hx))
            z = float(rng.uniform(sz0 + hz, sz1 - hz))
        if all(np.hypot(x - o.pos[0], z - o.pos[2]) > 0.24 for o in others if o.parent == rec.oid):
            return (round(x, 4), round(sy, 4), round(z, 4))
    return None


def _populate(fp: FloorPlan, rng: np.random.Generator, classes: list[str], counts: dict[str, int],
              hosts: dict[str, list[Receptacle]]) -> list[Thing]:  # fmt: skip
    """The objects of a trial, each on a random receptacle (``hosts`` overrides where a class may start)."""
    things: list[Thing] = []
    for cls in classes:
        for _ in range(counts.get(cls, 1)):
            cands = hosts.get(cls) or [
                r for r in fp.receptacles if r.kind in ("surface", "free", "sink") and r.cls != "GarbageCan"
            ]
            for _ in range(20):
                rec = cands[int(rng.integers(len(cands)))]
                spot = _spot_on(rec, SIZES.get(cls, DEFAULT_SIZE), rng, things)
                if spot is not None:
                    break
            else:
                raise Retry("no room for objects")
            name = f"{cls}_{int(rng.integers(1 << 32)):08x}"
            oid = fmt_id(cls, spot[0], spot[1], spot[2])
            things.append(Thing(cls, name, spot, rec.oid, oid, rot=int(rng.choice([0, 90]))))
    if fp.lamp_id is not None:
        things.append(lamp_thing(fp))
    ids = [t.oid for t in things]
    if len(set(ids)) != len(ids):
        raise Retry("duplicate ids")
    return things


def _object_pool(fp: FloorPlan, task_type: str, sliced: bool) -> list[str]:
    """The room's classes that can be the target of this task type."""
    classes = list(fp.object_classes)
    allowed = {
        "pick_heat_then_place_in_recep": HEATABLE,
        "pick_cool_then_place_in_recep": COOLABLE,
        "pick_clean_then_place_in_recep": CLEANABLE,
    }.get(task_type, SLICEABLE if sliced else None)
    if allowed is not None:
        return [c for c in classes if c in allowed]
    return [c for c in classes if c not in ("Knife",)] if fp.room == "kitchen" else classes


@dataclass
class Setup:
    """Where a trial starts: its things, the target objects and class, the destination and the start pose."""

    things: list[Thing]
    targets: list[Thing]
    obj_cls: str
    sliced: bool
    dest: Receptacle | None
    start: tuple[int, int, int]
    init: list[tuple[str, tuple[float, float, float], int]]  # (name, position, rotation) before any action


def _destination(fp: FloorPlan, rng: np.random.Generator, task_type: str, sliced: bool,
                 start_recs: set[str]) -> Receptacle | None:  # fmt: skip
    """A receptacle other than where the targets start (kitchen put tasks sometimes go into one)."""
    if task_type == "look_at_obj_in_light":
        return None
    recs = fp.receptacles
    cands = [
        r for r in recs if r.kind in ("surface", "free") and r.oid not in start_recs and r.oid != fp.lamp_host
    ]
    if fp.room == "kitchen" and task_type == "pick_and_place_simple" and not sliced and rng.random() < 0.3:
        cands += [
            r
            for r in recs
            if r.kind in ("inside", "sink") and r.cls != "Microwave" and r.oid not in start_recs
        ]
    if not cands:
        raise Retry("no destination")
    return pick(rng, cands)


def _setup(fp: FloorPlan, rng: np.random.Generator, task_type: str) -> Setup:
    """Draw the target class, distractors, where everything starts, the destination and the start pose."""
    sliced = task_type == "pick_and_place_simple" and fp.room == "kitchen" and rng.random() < 0.5
    pool = _object_pool(fp, task_type, sliced)
    if not pool:
        raise Retry("no object for task")
    obj_cls = pick(rng, pool)
    n_distract = int(rng.integers(4, 8))
    others = [c for c in fp.object_classes if c != obj_cls and not (sliced and c == "Knife")]
    distract = [others[k] for k in rng.choice(len(others), size=min(n_distract, len(others)), replace=False)]
    present = [obj_cls] + distract + (["Knife"] if sliced else [])
    counts = {obj_cls: 2 if task_type == "pick_two_obj_and_place" else 1}
    # Where things start: mostly on surfaces; kitchen things sometimes in the fridge or a cabinet.
    hosts: dict[str, list[Receptacle]] = {}
    no_inside = ("pick_cool_then_place_in_recep", "pick_two_obj_and_place")
    if fp.room == "kitchen" and task_type not in no_inside and not sliced and rng.random() < 0.2:
        hosts[obj_cls] = [pick(rng, [r for r in fp.receptacles if r.cls in ("Fridge", "Cabinet")])]
    things = _populate(fp, rng, present, counts, hosts)
    targets = [t for t in things if t.cls == obj_cls]
    dest = _destination(fp, rng, task_type, sliced, {t.parent for t in targets})
    start_pts = sorted(fp.reachable)
    si, sj = start_pts[int(rng.integers(len(start_pts)))]
    init = [(t.name, t.pos, t.rot) for t in things if t.pickupable]
    return Setup(things, targets, obj_cls, sliced, dest, (si, sj, int(rng.integers(4))), init)


# --- the expert's subgoals ---------------------------------------------------------------------------


@dataclass
class Expert:
    """The subgoals the expert chains (goto, pick up, put), recorded in an episode with their language.

    ``rng`` draws the expert's choices.
    """

    ep: Episode
    rng: np.random.Generator
    ann_steps: list[tuple[str, dict]] = field(default_factory=list)  # (step kind, fields) for the language

    @property
    def fp(self) -> FloorPlan:
        """The floor plan of the episode."""
        return self.ep.fp

    def goto_thing(self, t: Thing) -> None:
        """Navigate to a thing (GotoLocation named by its receptacle)."""
        rec = self.fp.recep(t.parent)
        word = self.ep.goto(point_target(self.fp, t.pos, t.parent), rec.cls)
        self.ann_steps.append(("goto", {"dir": word, "dest": rec.cls}))

    def goto_rec(self, rec: Receptacle) -> None:
        """Navigate to a receptacle."""
        word = self.ep.goto(box_target(rec), rec.cls)
        self.ann_steps.append(("goto", {"dir": word, "dest": rec.cls}))

    def pick_thing(self, t: Thing) -> None:
        """PickupObject subgoal: open the receptacle if needed, take the thing, close it."""
        rec = self.fp.recep(t.parent)
        planner = {"action": "PickupObject", "objectId": t.oid, "forceVisible": True}
        self.ep.subgoal("PickupObject", [pddl_name(t.cls)], planner)
        if rec.openable:
            self.ep.open(rec)
        self.ep.pickup(t)
        if rec.openable:
            self.ep.close(rec)
        self.ann_steps.append(("pickup", {"obj": t.cls, "recep": rec.cls}))

    def put_on(self, rec: Receptacle) -> None:
        """PutObject subgoal: open the receptacle if needed, put the held thing, close it."""
        held = self.ep.held
        assert held is not None
        planner = {
            "action": "PutObject",
            "objectId": held.oid,
            "receptacleObjectId": rec.oid,
            "forceVisible": True,
        }
        self.ep.subgoal("PutObject", [pddl_name(held.cls), pddl_name(rec.cls)], planner)
        if rec.openable:
            self.ep.open(rec)
        self.ep.put(rec)
        if rec.openable:
            self.ep.close(rec)
        self.ann_steps.append(("put", {"obj": held.cls, "recep": rec.cls}))

    def slice_and_take(self, target: Thing) -> None:
        """Fetch the knife, slice the target, put the knife down beside it and pick up a slice."""
        ep, obj_cls = self.ep, target.cls
        knife = next(t for t in ep.world.things if t.cls == "Knife")
        self.goto_thing(knife)
        self.pick_thing(knife)
        self.goto_thing(target)
        ep.subgoal("SliceObject", [pddl_name(obj_cls)], {"action": "SliceObject", "objectId": target.oid})
        ep.slice(target)
        self.ann_steps.append(("slice", {"obj": obj_cls}))
        host = self.fp.recep(target.parent)
        put = {"action": "PutObject", "objectId": knife.oid, "receptacleObjectId": host.oid}
        ep.subgoal("PutObject", ["knife", pddl_name(host.cls)], put)
        ep.put(host)
        self.ann_steps.append(("put", {"obj": "Knife", "recep": host.cls}))
        slice_id = ep.world.next_slice_id(target)
        ep.subgoal("PickupObject", [pddl_name(obj_cls)], {"action": "PickupObject", "objectId": slice_id})
        ep.pickup(target, slice_id)
        self.ann_steps.append(("pickup_slice", {"obj": obj_cls}))

    def fetch(self, s: Setup) -> None:
        """Go to the first target and pick it up (a slice of it when the task is sliced)."""
        if s.sliced:
            self.slice_and_take(s.targets[0])
        else:
            self.goto_thing(s.targets[0])
            self.pick_thing(s.targets[0])

    def deliver(self, dest: Receptacle) -> None:
        """Go to the destination and put the held object there."""
        self.goto_rec(dest)
        self.put_on(dest)


# --- one solution per task type: each returns (parent_target, toggle_target) --------------------------


def _pick_and_place_simple(x: Expert, s: Setup) -> tuple[str, str]:
    assert s.dest is not None
    x.fetch(s)
    x.deliver(s.dest)
    return s.dest.cls, ""


def _pick_two_obj_and_place(x: Expert, s: Setup) -> tuple[str, str]:
    """Take the object the class resolves to at the first one's place (either will do), then the other."""
    assert s.dest is not None
    x.goto_thing(s.targets[0])
    try:
        first = resolve(x.ep.world, s.obj_cls).target
    except ActionFailed as failure:
        raise Retry(failure.reason) from None
    if not isinstance(first, Thing) or first.parent != s.targets[0].parent:
        raise Retry(f"{s.obj_cls} resolves to an object elsewhere")
    x.pick_thing(first)
    x.deliver(s.dest)
    second = next(t for t in s.targets if t is not first)
    x.goto_thing(second)
    x.pick_thing(second)
    x.deliver(s.dest)
    return s.dest.cls, ""


def _look_at_obj_in_light(x: Expert, s: Setup) -> tuple[str, str]:
    """Take the object to a floor lamp and switch it on.

    The desk lamp instead, half the time when there are both.
    """
    x.fetch(s)
    ep, fp = x.ep, x.fp
    lamp_rec = next((r for r in fp.receptacles if r.kind == "lamp"), None)
    if lamp_rec is not None and (fp.lamp_id is None or x.rng.random() < 0.5):
        word = ep.goto(box_target(lamp_rec), "FloorLamp")
        lamp_cls, lamp_oid, lamp_box = "FloorLamp", lamp_rec.oid, recep_boxes(ep.world, lamp_rec)[-1]
    else:
        lamp = next(t for t in ep.world.things if t.cls == "DeskLamp")
        word = ep.goto(point_target(fp, lamp.pos, lamp.parent), "DeskLamp")
        lamp_cls, lamp_oid, lamp_box = "DeskLamp", lamp.oid, thing_boxes(ep.world, lamp)[-1]
    x.ann_steps.append(("goto", {"dir": word, "dest": lamp_cls}))
    ep.subgoal(
        "ToggleObject",
        [lamp_cls.lower()],
        {"action": "ToggleObject", "objectId": lamp_oid, "forceVisible": True},
    )
    ep.toggle(lamp_oid, True, lamp_box)
    x.ann_steps.append(("toggle", {"lamp": lamp_cls}))
    return "", lamp_cls


def _appliance(x: Expert, s: Setup, cls: str, kind: str) -> None:
    """Heat or cool the object.

    Heat: in the microwave (put in, close, run, open, take out, close); cool: in the fridge, the same without
    running.
    """
    ep = x.ep
    app = {r.cls: r for r in x.fp.receptacles}[cls]
    x.goto_rec(app)
    ep.subgoal(kind, [pddl_name(s.obj_cls)], {"action": kind, "objectId": app.oid, "forceVisible": True})
    t = ep.held
    assert t is not None
    ep.open(app)
    ep.put(app)
    ep.close(app)
    box = recep_box(ep.world, app)
    if kind == "HeatObject":
        ep.toggle(app.oid, True, box)
        ep.toggle(app.oid, False, box)
    ep.open(app)
    ep.pickup(t)
    ep.close(app)
    x.ann_steps.append(("heat" if kind == "HeatObject" else "cool", {"obj": s.obj_cls}))


def _wash(x: Expert, s: Setup) -> None:
    """Clean: put the object in the sink, run the faucet, and take the object back."""
    ep = x.ep
    sink = {r.cls: r for r in x.fp.receptacles}["Sink"]
    x.goto_rec(sink)
    t = ep.held
    assert t is not None
    faucet = sink.extra_ids["faucet"]
    clean = {"action": "CleanObject", "cleanObjectId": t.oid, "objectId": faucet, "forceVisible": True}
    ep.subgoal("CleanObject", [pddl_name(s.obj_cls)], clean)
    ep.put(sink)
    fbox = faucet_box(ep.world, sink)
    extra = {"cleanObjectId": t.oid, "forceVisible": True}
    ep.toggle(faucet, True, fbox, **extra)
    ep.toggle(faucet, False, fbox, **extra)
    ep.pickup(t)
    x.ann_steps.append(("clean", {"obj": s.obj_cls}))


def _change_then_place(x: Expert, s: Setup, change: Callable[[Expert, Setup], None]) -> tuple[str, str]:
    """Fetch the object, change its state (heat, cool, clean), then deliver it."""
    assert s.dest is not None
    x.fetch(s)
    change(x, s)
    x.deliver(s.dest)
    return s.dest.cls, ""


def _pick_heat_then_place_in_recep(x: Expert, s: Setup) -> tuple[str, str]:
    return _change_then_place(x, s, lambda x, s: _appliance(x, s, "Microwave", "HeatObject"))


def _pick_cool_then_place_in_recep(x: Expert, s: Setup) -> tuple[str, str]:
    return _change_then_place(x, s, lambda x, s: _appliance(x, s, "Fridge", "CoolObject"))


def _pick_clean_then_place_in_recep(x: Expert, s: Setup) -> tuple[str, str]:
    return _change_then_place(x, s, _wash)


SOLUTIONS: dict[str, Callable[[Expert, Setup], tuple[str, str]]] = {
    "pick_and_place_simple": _pick_and_place_simple,
    "pick_two_obj_and_place": _pick_two_obj_and_place,
    "look_at_obj_in_light": _look_at_obj_in_light,
    "pick_heat_then_place_in_recep": _pick_heat_then_place_in_recep,
    "pick_cool_then_place_in_recep": _pick_cool_then_place_in_recep,
    "pick_clean_then_place_in_recep": _pick_clean_then_place_in_recep,
}


@dataclass
class Trial:
    """An expert trajectory with what the writer needs: the episode, set-up, pddl params and language."""

    episode: Episode
    setup: Setup
    pddl: dict[str, Any]
    ann_steps: list[tuple[str, dict]]
    src_cls: str


def make_trial(
    fp: FloorPlan, rng: np.random.Generator, task_type: str, render: bool, world_seed: int
) -> Trial:
    """One expert trajectory of the given task type in the floor plan (raises Retry when it can't).

    ``rng`` draws the trial and the expert's choices; the world's own randomness is seeded by ``world_seed``
    (the trial's ``scene.random_seed``), so an environment replaying the trial gets the same world.
    """
    s = _setup(fp, rng, task_type)
    ep = Episode(World(fp, s.things, s.start, np.random.default_rng(world_seed)), render=render)
    x = Expert(ep, rng)
    src_cls = fp.recep(s.targets[0].parent).cls
    parent, toggle = SOLUTIONS[task_type](x, s)
    ep.subgoal("NoOp", [], {"action": "End", "value": 1})
    ep.high_idx = len(ep.high_pddl) - 2  # the final frame belongs to the last real subgoal
    ep.finish()
    n = len(ep.low_actions)
    if not (8 <= n <= 90):
        raise Retry(f"episode of {n} actions")
    pddl = {
        "mrecep_target": "",
        "object_sliced": bool(s.sliced),
        "object_target": s.obj_cls,
        "parent_target": parent,
        "toggle_target": toggle,
    }
    return Trial(ep, s, pddl, x.ann_steps, src_cls)


# --- goal conditions --------------------------------------------------------------------------------------


def _objects(world: World, pddl: Mapping[str, Any]) -> list[Thing]:
    """The objects of the target class (slices of it when the task is sliced), the held one included."""
    objs = list(world.things)
    if world.held is not None and not any(world.held is t for t in objs):
        objs.append(world.held)
    want_slice = bool(pddl["object_sliced"])
    return [t for t in objs if t.cls == pddl["object_target"] and t.is_slice == want_slice]


def _in_receptacle(world: World, t: Thing, cls: str) -> bool:
    return t.parent != "held" and world.fp.recep(t.parent).cls == cls


def _placed_with_state(world: World, pddl: Mapping[str, Any], changed: set[str]) -> tuple[int, int]:
    """In place, changed (heated / cooled / cleaned), and both: ALFRED's three conditions."""
    objs = _objects(world, pddl)
    placed = {t.oid for t in objs if _in_receptacle(world, t, pddl["parent_target"])}
    done = {t.oid for t in objs if t.oid in changed}
    return int(bool(placed)) + int(bool(done)) + int(bool(placed & done)), 3


def _sliced_condition(world: World, pddl: Mapping[str, Any]) -> tuple[int, int]:
    """(met, total) of "the object was sliced" (0, 0 when the task is not sliced)."""
    if not pddl["object_sliced"]:
        return 0, 0
    return int(any(t.cls == pddl["object_target"] and t.sliced for t in world.things)), 1


def _goal_pick_and_place(world: World, pddl: Mapping[str, Any]) -> tuple[int, int]:
    met, total = _sliced_condition(world, pddl)
    placed = any(_in_receptacle(world, t, pddl["parent_target"]) for t in _objects(world, pddl))
    return met + int(placed), total + 1


def _goal_pick_two(world: World, pddl: Mapping[str, Any]) -> tuple[int, int]:
    met, total = _sliced_condition(world, pddl)
    counts: dict[str, int] = {}
    for t in _objects(world, pddl):
        if _in_receptacle(world, t, pddl["parent_target"]):
            counts[t.parent] = counts.get(t.parent, 0) + 1
    return met + min(max(counts.values(), default=0), 2), total + 2


def _goal_look_in_light(world: World, pddl: Mapping[str, Any]) -> tuple[int, int]:
    met, total = _sliced_condition(world, pddl)
    lamp = pddl["toggle_target"]
    lit = any(oid.split("|")[0] == lamp for oid in world.on)
    held = world.held is not None and any(world.held is t for t in _objects(world, pddl))
    return met + int(lit) + int(held), total + 2


GOAL_CONDITIONS: dict[str, Callable[[World, Mapping[str, Any]], tuple[int, int]]] = {
    "pick_and_place_simple": _goal_pick_and_place,
    "pick_two_obj_and_place": _goal_pick_two,
    "look_at_obj_in_light": _goal_look_in_light,
    "pick_heat_then_place_in_recep": lambda w, p: _placed_with_state(w, p, w.heated),
    "pick_cool_then_place_in_recep": lambda w, p: _placed_with_state(w, p, w.cooled),
    "pick_clean_then_place_in_recep": lambda w, p: _placed_with_state(w, p, w.cleaned),
}


def goal_conditions(task_type: str, world: World, pddl: Mapping[str, Any]) -> tuple[int, int]:
    """(conditions met, total) of a task in the world's current state; success is met == total."""
    if task_type not in GOAL_CONDITIONS:
        raise ValueError(f"unknown task type {task_type!r}; expected one of {sorted(GOAL_CONDITIONS)}")
    return GOAL_CONDITIONS[task_type](world, pddl)
