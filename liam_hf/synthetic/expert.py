"""The expert's recorder.

Runs planned actions in a ``World`` and records what ALFRED's ``traj_data.json`` holds (low actions with their
discrete names, bounding boxes and API arguments, the subgoals of ``high_pddl``) and the frame before each
action (plus one after the last).
"""

from __future__ import annotations

from liam_hf.data.maps import STEP_M
from liam_hf.processing.processing_liam import API_TO_DISCRETE, INTERACTION_ACTIONS
from liam_hf.synthetic.floorplan import Receptacle
from liam_hf.synthetic.interact import resolve
from liam_hf.synthetic.painter import Box, projected_bbox
from liam_hf.synthetic.planner import Target, best_horizon, plan_navigation, turn_word
from liam_hf.synthetic.rendering import Scene, camera, recep_box, scene, thing_box
from liam_hf.synthetic.world import NAVIGATION, ActionFailed, Thing, World


class Retry(Exception):
    """This trial cannot be made (no path, no room for an object, ...): the generator draws another."""


def pddl_name(cls: str) -> str:
    """A class as ALFRED's high-level PDDL arguments name it."""
    return "sinkbasin" if cls == "Sink" else cls.lower()


class Episode:
    """Runs the expert in a world and records low actions, subgoals and frames."""

    def __init__(self, world: World, render: bool = True) -> None:
        self.world = world
        self.fp = world.fp
        self.low_actions: list[dict] = []
        self.high_pddl: list[dict] = []
        self.scenes: list[Scene] = []
        self.images: list[dict] = []
        self.render_enabled = render
        self.high_idx = 0

    @property
    def held(self) -> Thing | None:
        """The thing the agent holds, or None."""
        return self.world.held

    def frames(self) -> list[bytes]:
        """The PNG bytes of the recorded frames, painted now (a trial that fails to finish never paints)."""
        return [s.png() for s in self.scenes]

    def _frame(self) -> None:
        if self.render_enabled:
            self.scenes.append(scene(self.world))
        n = len(self.images)
        self.images.append(
            {"high_idx": self.high_idx, "image_name": f"{n:09d}.png", "low_idx": len(self.low_actions)}
        )

    def act(self, action: str, target_box: Box | None = None, **api: object) -> None:
        """Record the frame before the action, then the action, then apply its effect on the pose."""
        self._frame()
        discrete = API_TO_DISCRETE[action]
        if discrete in INTERACTION_ACTIONS:
            bbox = projected_bbox(camera(self.world), target_box) if target_box is not None else None
            bbox = bbox or [0, 0, 299, 299]
            args = {"bbox": bbox, "point": [(bbox[0] + bbox[2]) // 2, (bbox[1] + bbox[3]) // 2]}
            api_action = {"action": action, **api}
        else:
            args = {}
            api_action = {"action": action, "forceAction": True}
            if action == "MoveAhead":
                api_action["moveMagnitude"] = 0.25
        self.low_actions.append(
            {
                "api_action": api_action,
                "discrete_action": {"action": discrete, "args": args},
                "high_idx": self.high_idx,
            }
        )
        if discrete in NAVIGATION:
            NAVIGATION[discrete](self.world)

    def finish(self) -> None:
        """The last frame, after the last action (for <<stop>>)."""
        self._frame()
        self.images[-1]["low_idx"] = len(self.low_actions) - 1
        self.images[-1]["high_idx"] = self.low_actions[-1]["high_idx"]

    def subgoal(self, action: str, args: list[str], planner: dict) -> None:
        """Start a subgoal of ``high_pddl``; the following low actions belong to it."""
        self.high_pddl.append(
            {
                "discrete_action": {"action": action, "args": args},
                "high_idx": len(self.high_pddl),
                "planner_action": planner,
            }
        )
        self.high_idx = len(self.high_pddl) - 1

    def goto(self, target: Target, dest_cls: str) -> str:
        """GotoLocation: navigate, then look down / up to centre the target. Returns the turn word."""
        start = self.world.state
        plan = plan_navigation(self.fp, start, target)
        if plan is None:
            raise Retry("no path")
        actions, final = plan
        fx, fz = self.fp.xz(final[0], final[1])
        word = turn_word(actions, self.fp, start, target)
        hz = best_horizon(self.fp, final, target.aim)
        if not actions and hz == self.world.horizon:
            raise Retry("already there: a GotoLocation subgoal without low actions")
        loc = f"loc|{round(fx / STEP_M)}|{round(fz / STEP_M)}|{final[2]}|{hz}"
        self.subgoal("GotoLocation", [pddl_name(dest_cls)], {"action": "GotoLocation", "location": loc})
        for a in actions:
            self.act(a)
        while self.world.horizon < hz:
            self.act("LookDown")
        while self.world.horizon > hz:
            self.act("LookUp")
        return word

    # -- interactions: check the class names the instance, record, then change the world --
    def check_resolves(self, cls: str, oid: str) -> None:
        """The class of an interaction must resolve to the instance the expert means.

        It will when an environment replays the action by class (Retry when it would not).
        """
        try:
            inst = resolve(self.world, cls)
        except ActionFailed as failure:
            raise Retry(failure.reason) from None
        if inst.oid != oid:
            raise Retry(f"{cls} resolves to {inst.oid}, not {oid}")

    def open(self, rec: Receptacle) -> None:
        """Record OpenObject on `rec` and open it."""
        self.check_resolves(rec.cls, rec.oid)
        self.act("OpenObject", recep_box(self.world, rec), objectId=rec.oid)
        self.world.open(rec)

    def close(self, rec: Receptacle) -> None:
        """Record CloseObject on `rec` and close it."""
        self.check_resolves(rec.cls, rec.oid)
        self.act("CloseObject", recep_box(self.world, rec), objectId=rec.oid)
        self.world.close(rec)

    def pickup(self, t: Thing, slice_id: str | None = None) -> None:
        """Record PickupObject of `t` (or of its slice `slice_id`) and pick it up."""
        self.check_resolves(t.cls, t.oid)
        self.act("PickupObject", thing_box(self.world, t), objectId=slice_id or t.oid)
        self.world.pickup(t, slice_id)

    def put(self, rec: Receptacle) -> None:
        """Record PutObject of the held thing into `rec` and put it there."""
        t = self.world.check_put(rec)
        self.check_resolves(rec.cls, rec.oid)
        api = {"forceAction": True, "objectId": t.oid, "placeStationary": True, "receptacleObjectId": rec.oid}
        self.act("PutObject", recep_box(self.world, rec), **api)
        self.world.put(rec)

    def slice(self, t: Thing) -> None:
        """Record SliceObject of `t` and slice it."""
        self.check_resolves(t.cls, t.oid)
        self.act("SliceObject", thing_box(self.world, t), objectId=t.oid)
        self.world.slice(t)

    def toggle(self, oid: str, on: bool, box: Box, **extra: object) -> None:
        """Record ToggleObjectOn / Off of `oid` and switch it."""
        self.check_resolves(oid.split("|")[0], oid)
        self.act("ToggleObjectOn" if on else "ToggleObjectOff", box, objectId=oid, **extra)
        self.world.toggle(oid, on)
