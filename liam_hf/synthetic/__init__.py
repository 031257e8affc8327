"""The synthetic mini-ALFRED world.

Procedural rooms, an expert planner and rendered frames, written in the exact ALFRED ``json_2.1.0`` layout so
the real reader and map code run on it, and the same world as a ``gymnasium`` environment.

What carries the learnable signal:

* Language picks the task: every room holds several object classes and several receptacles, and only
  the goal / step instructions say which object to take and where it goes (and, for the navigation
  steps, roughly which way to turn first).
* Frames show the scene from the agent's pose (60 degree field of view, camera horizon), with
  class-distinctive colours and shapes, so the expert's next action is readable from the frame: the
  planner turns toward the target (it breaks ties between shortest paths in favour of facing it),
  walks while it is ahead, stops when it is close, looks down/up to centre it and then interacts.
  Openable receptacles look different open and closed, microwaves and lamps light up when on, the
  faucet runs, a sliced object falls into slices and the held object shows at the bottom right.

Modules: ``catalogue`` (classes, sizes, colours, task types), ``floorplan`` (rooms), ``planner`` (the
expert's navigation), ``world`` (the state of an episode and the rules of the actions), ``rendering`` and
``painter`` (frames), ``expert`` (recording ALFRED's actions), ``tasks`` (set-up, solution and goal
conditions per task type), ``language`` (instructions), ``writer`` (the dataset); ``interact`` (object
classes resolved to instances), ``mapping`` (the semantic map step by step) and ``env``
(``SyntheticAlfredEnv``, imported on first use so the generator does not need gymnasium loaded).
"""

from liam_hf.synthetic.catalogue import FLOOR_PLAN_BASE, TASK_TYPES, class_colors
from liam_hf.synthetic.writer import generate_synthetic_alfred, tree_digest

__all__ = [
    "FLOOR_PLAN_BASE",
    "TASK_TYPES",
    "SyntheticAlfredEnv",
    "class_colors",
    "generate_synthetic_alfred",
    "tree_digest",
]


def __getattr__(name: str) -> object:
    if name == "SyntheticAlfredEnv":
        from liam_hf.synthetic.env import SyntheticAlfredEnv

        return SyntheticAlfredEnv
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
