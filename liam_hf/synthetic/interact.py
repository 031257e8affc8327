"""Interactions named by an object class, as a policy predicts them.

The class resolves to the nearest visible instance in front of the agent (ALFRED resolves a predicted mask to
the object under it), and the action is applied to that instance by the world's rules.

An instance is visible when it is drawn in the current frame (some box of it projects into the 300 x 300
view; things inside closed receptacles and the held thing are not drawn) and within ``REACH`` metres of the
agent (ALFRED's visibility distance), measured on the floor to the thing's centre or to the nearest point of
the receptacle's footprint. Among visible instances of the class the nearest wins, then the one nearest the
centre of the view. Occlusion is not modelled.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from liam_hf.synthetic.floorplan import Receptacle
from liam_hf.synthetic.painter import Box, projected_bbox
from liam_hf.synthetic.rendering import camera, faucet_box, recep_boxes, thing_boxes
from liam_hf.synthetic.world import TOGGLEABLE_RECEPTACLES, ActionFailed, Thing, World

#: Metres within which an instance can be interacted with (ALFRED's visibility distance).
REACH = 1.5


@dataclass
class Instance:
    """One interactable instance: a thing, a receptacle, or a sink's faucet (``target`` is then the sink)."""

    cls: str
    oid: str
    target: Thing | Receptacle
    boxes: list[Box]
    distance: float
    off_centre: float = 0.0  # radians between the view direction and the instance


def _rect_distance(x: float, z: float, rect: tuple[float, float, float, float]) -> float:
    x0, x1, z0, z1 = rect
    return math.hypot(max(x0 - x, 0.0, x - x1), max(z0 - z, 0.0, z - z1))


def instances(world: World) -> list[Instance]:
    """Every instance that is drawn now (receptacles, faucets, things not hidden), with its distance."""
    x, z = world.position
    out = []
    for rec in world.fp.receptacles:
        dist = _rect_distance(x, z, rec.footprint)
        out.append(Instance(rec.cls, rec.oid, rec, recep_boxes(world, rec), dist))
        if "faucet" in rec.extra_ids:
            out.append(Instance("Faucet", rec.extra_ids["faucet"], rec, [faucet_box(world, rec)], dist))
    for t in world.things:
        if not world.hidden(t):
            dist = math.hypot(t.pos[0] - x, t.pos[2] - z)
            out.append(Instance(t.cls, t.oid, t, thing_boxes(world, t), dist))
    return out


def visible_instances(world: World, cls: str) -> list[Instance]:
    """The instances of ``cls`` in view and in reach, nearest first (then nearest the view's centre)."""
    cam = camera(world)
    x, z = world.position
    heading = math.radians(cam.rotation)
    found = []
    for inst in instances(world):
        if inst.cls != cls or inst.distance > REACH:
            continue
        if not any(projected_bbox(cam, b) is not None for b in inst.boxes):
            continue
        cx, _, cz = inst.boxes[0].center()
        bearing = math.atan2(cx - x, cz - z) - heading
        inst.off_centre = abs(math.atan2(math.sin(bearing), math.cos(bearing)))
        found.append(inst)
    return sorted(found, key=lambda i: (round(i.distance, 6), round(i.off_centre, 6), i.oid))


def resolve(world: World, cls: str) -> Instance:
    """The instance an interaction with ``cls`` acts on; ActionFailed when none is visible and in reach."""
    found = visible_instances(world, cls)
    if not found:
        raise ActionFailed(f"no visible {cls} within {REACH} m in front of the agent")
    return found[0]


def interact(world: World, action: str, inst: Instance) -> str:
    """Apply an interaction (a discrete ALFRED name) to a resolved instance; ActionFailed leaves no change.

    Returns the object id acted on (ALFRED's ``objectId``: a slice's own id when a slice is picked up).
    """
    target = inst.target
    if action in ("ToggleObjectOn", "ToggleObjectOff"):
        toggleable = inst.cls in ("Faucet", "DeskLamp") or (
            isinstance(target, Receptacle) and target.cls in TOGGLEABLE_RECEPTACLES
        )
        if not toggleable:
            raise ActionFailed(f"{inst.cls} cannot be toggled")
        world.toggle(inst.oid, action == "ToggleObjectOn")
    elif action == "PutObject":
        if not isinstance(target, Receptacle) or inst.cls == "Faucet":
            raise ActionFailed(f"nothing can be put on or in {inst.cls}")
        world.put(target)
    elif isinstance(target, Receptacle):
        if action == "OpenObject":
            world.open(target)
        elif action == "CloseObject":
            world.close(target)
        else:
            raise ActionFailed(
                f"{inst.cls} cannot be {'picked up' if action == 'PickupObject' else 'sliced'}"
            )
    elif action == "PickupObject":
        slice_id = world.next_slice_id(target) if target.sliced else None
        world.pickup(target, slice_id)
        return slice_id or inst.oid
    elif action == "SliceObject":
        world.slice(target)
    else:
        raise ActionFailed(f"{inst.cls} cannot be {'opened' if action == 'OpenObject' else 'closed'}")
    return inst.oid
