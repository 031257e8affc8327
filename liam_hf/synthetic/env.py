"""The synthetic world as a ``gymnasium`` environment: any generated trial, played step by step."""

from __future__ import annotations

import json
import os
import string
from collections.abc import Mapping
from pathlib import Path
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from liam_hf.data.alfred import LayoutStore, default_layouts_dir, read_traj_json
from liam_hf.data.maps import GRID_CELLS, NUM_BASE_CHANNELS, STEP_M
from liam_hf.processing.processing_liam import (
    ACTION_TO_ID,
    ACTIONS,
    API_TO_DISCRETE,
    INTERACTION_ACTIONS,
    NO_OBJECT,
    NUM_REAL_ACTIONS,
    OBJECT_TO_ID,
    OBJECTS,
    STOP_ACTION,
)
from liam_hf.synthetic.catalogue import TASK_TYPES
from liam_hf.synthetic.floorplan import SYNTHETIC_FILE, FloorPlan, floor_plan_from_json
from liam_hf.synthetic.interact import interact, resolve
from liam_hf.synthetic.mapping import EpisodeMap
from liam_hf.synthetic.rendering import render_image
from liam_hf.synthetic.tasks import goal_conditions
from liam_hf.synthetic.world import NAVIGATION, ActionFailed, World, things_from_poses

#: ALFRED's limits: an episode ends after this many failed actions, or this many actions.
MAX_FAILURES = 10
MAX_STEPS = 1000
FRAME_SIZE = 300
#: The observation dictionary's keys. The frame and the map cost most of a step; an environment made with
#: ``observation_keys`` leaving them out neither renders (until ``render()``) nor builds the map.
OBS_FRAME, OBS_MAP = "rgb", "semantic_map"
OBSERVATION_KEYS = (OBS_FRAME, "goal", "instructions", "pose", OBS_MAP)
#: What every observation holds, whatever ``observation_keys`` leaves out: the instruction and the pose.
OBS_ALWAYS = ("goal", "instructions", "pose")
_TEXT = spaces.Text(max_length=2000, charset=string.printable)


class SyntheticAlfredEnv(gym.Env):
    """One synthetic mini-ALFRED trial as an environment (``gymnasium.Env``, ``render_mode="rgb_array"``).

    ``reset(seed=None, options={"trial": T, "annotation": k})``: ``T`` is a trial folder (or its
    ``traj_data.json``) of a dataset written by ``generate_synthetic_alfred``, or the parsed ``traj_data``
    dict (then ``layouts_dir`` must be given, here or in options); ``k`` picks the language annotation
    (default 0). Without options, the constructor's ``trial`` is used again. The world is rebuilt exactly
    as the generator's expert saw it: replaying the recorded actions reproduces the raw frames pixel for
    pixel.

    Observation (a dict, ``observation_space``):

    * ``rgb``: uint8 (300, 300, 3), the egocentric frame (equal to ``render()``).
    * ``goal``: str, the annotation's goal (``task_desc``); ``instructions``: tuple of str, its step
      sentences (``high_descs``), both stripped as ``load_alfred`` strips them.
    * ``pose``: float32 (4,), world x, z (metres), rotation and camera horizon (degrees, + looks down).
    * ``semantic_map``: float32 (4 + len(map_object_classes), R, R), R = ``map_resolution`` (60): what the
      agent has seen so far, rasterised as ``liam_hf.data.semantic_maps`` rasterises a dataset row.

    ``observation_keys`` (default: all of ``OBSERVATION_KEYS``) picks the keys observations hold. A policy
    that reads no frame (a blind baseline) runs faster without ``rgb``: the frame is then drawn only when
    ``render()`` asks for it. Without ``semantic_map`` the map is not built at all.

    Action: a dict ``{"action": a, "object": o}``. ``a`` is one of the 12 ALFRED low actions or
    ``<<stop>>``, as a name (discrete ``MoveAhead_25`` or API ``MoveAhead``) or an id of the model's
    vocabulary (``ACTIONS``, 0-12). ``o`` names the object class of an interaction (ids 5-11): a name or id of
    the 82-class vocabulary (``OBJECTS``); ``None`` / ``NoObject`` / 0 means none. The class is resolved to
    the nearest visible instance in reach in front of the agent (``liam_hf.synthetic.interact``); ``o`` is
    ignored for other actions. ``action_space`` is ``Dict(action=Discrete(13), object=Discrete(82))``.

    ``step`` returns ``(observation, reward, terminated, truncated, info)``: terminated at ``<<stop>>``;
    truncated after ``max_failures`` (10) failed actions or ``max_steps`` (1,000) actions, ALFRED's limits;
    reward 1.0 on the step that ends a successful episode, else 0.0. A failed action (blocked move, no such
    object in reach, a closed receptacle, ...)
    changes nothing and is counted. ``info``: ``action`` (discrete name), ``object`` (class or None),
    ``object_id`` (the instance acted on, ALFRED's objectId; None when none resolved), ``action_success``
    (bool), ``error`` (why it failed, else None), ``failures``, ``steps`` (calls to ``step``), ``path_length``
    (actions taken, stop excluded), ``expert_length`` (the trial's expert actions), ``goal_conditions_met``,
    ``goal_conditions_total``, ``success`` (all conditions met now; the episode's success is its value at the
    last step), ``goal_met_at_start`` (every goal condition already held when the episode began: a generated
    trial whose goal another instance already satisfies, which ALFRED's sampler would refuse; rollouts count
    and report these), ``task_type``, ``task_id``.

    Bad input (an unknown action, an object class outside the vocabulary, a step before ``reset`` or after
    the episode ended) raises ``ValueError`` / ``RuntimeError`` naming it, before anything changes.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"]}

    def __init__(
        self,
        trial: str | os.PathLike | Mapping[str, Any] | None = None,
        *,
        layouts_dir: str | os.PathLike | None = None,
        map_object_classes: tuple[str, ...] | list[str] = (),
        map_resolution: int = 60,
        max_steps: int = MAX_STEPS,
        max_failures: int = MAX_FAILURES,
        render_mode: str | None = "rgb_array",
        observation_keys: tuple[str, ...] | list[str] = OBSERVATION_KEYS,
    ) -> None:
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be 'rgb_array' or None, got {render_mode!r}")
        if isinstance(observation_keys, str) or not set(observation_keys) <= set(OBSERVATION_KEYS):
            raise ValueError(
                f"observation_keys must be a subset of {OBSERVATION_KEYS}, got {observation_keys!r}"
            )
        unknown = [c for c in map_object_classes if c not in OBJECT_TO_ID]
        if unknown:
            raise ValueError(f"map_object_classes: {unknown} are not in the 82-class vocabulary")
        if map_resolution < 1 or GRID_CELLS % map_resolution:
            raise ValueError(f"map_resolution must divide {GRID_CELLS}, got {map_resolution}")
        if max_steps < 1 or max_failures < 1:
            raise ValueError(f"max_steps and max_failures must be >= 1, got {max_steps}, {max_failures}")
        self.render_mode = render_mode
        self.max_steps, self.max_failures = max_steps, max_failures
        self.default_trial = trial
        self.layouts_dir = layouts_dir
        self.map_object_classes = tuple(map_object_classes)
        self.map_resolution = map_resolution
        self.observation_keys = tuple(k for k in OBSERVATION_KEYS if k in observation_keys)
        channels = NUM_BASE_CHANNELS + len(self.map_object_classes)
        spaces_by_key = {
            OBS_FRAME: spaces.Box(0, 255, (FRAME_SIZE, FRAME_SIZE, 3), np.uint8),
            "goal": _TEXT,
            "instructions": spaces.Sequence(_TEXT),
            "pose": spaces.Box(-np.inf, np.inf, (4,), np.float32),
            OBS_MAP: spaces.Box(0.0, 1.0, (channels, map_resolution, map_resolution), np.float32),
        }
        self.observation_space = spaces.Dict({k: spaces_by_key[k] for k in self.observation_keys})
        self.action_space = spaces.Dict(
            {"action": spaces.Discrete(NUM_REAL_ACTIONS), "object": spaces.Discrete(len(OBJECTS))}
        )
        self._floor_plans: dict[Path, FloorPlan] = {}
        self._layout_stores: dict[Path, LayoutStore] = {}
        self._episode: _Episode | None = None

    # -- gymnasium API --
    def reset(
        self, *, seed: int | None = None, options: Mapping[str, Any] | None = None
    ) -> tuple[dict[str, Any], dict[str, Any]]:
        """Start an episode of ``options["trial"]`` (or the constructor's trial); see the class docstring."""
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = sorted(set(options) - {"trial", "annotation", "layouts_dir"})
        if unknown:
            raise ValueError(
                f"reset options: unknown keys {unknown}; expected trial, annotation, layouts_dir"
            )
        trial = options.get("trial", self.default_trial)
        if trial is None:
            raise ValueError("reset: no trial; pass options={'trial': <trial folder or traj_data dict>}")
        episode = self._load(
            trial, options.get("annotation", 0), options.get("layouts_dir", self.layouts_dir)
        )
        self._episode = episode
        return episode.observation(), episode.info()

    def step(self, action: Mapping[str, Any]) -> tuple[dict[str, Any], float, bool, bool, dict[str, Any]]:
        """Take one action (``{"action": ..., "object": ...}``); see the class docstring."""
        if self._episode is None:
            raise RuntimeError("step() before reset(): call reset(options={'trial': ...}) first")
        if self._episode.done:
            raise RuntimeError(
                f"step() after the episode ended ({self._episode.end_reason}); call reset() to start another"
            )
        name, cls = parse_action(action)
        return self._episode.step(name, cls)

    def render(self) -> np.ndarray | None:
        """The current frame, uint8 (300, 300, 3) (None when ``render_mode`` is None)."""
        if self.render_mode is None:
            return None
        if self._episode is None:
            raise RuntimeError("render() before reset()")
        return self._episode.frame.copy()

    # -- loading a trial --
    def _load(self, trial: Any, annotation: Any, layouts_dir: Any) -> _Episode:
        if isinstance(trial, Mapping):
            traj, where = trial, "traj_data"
            if layouts_dir is None:
                raise ValueError("a traj_data dict needs layouts_dir= (the dataset's layouts/ folder)")
        elif isinstance(trial, (str, os.PathLike)):
            file = Path(trial)
            file = file / "traj_data.json" if file.is_dir() else file
            if not file.is_file():
                raise FileNotFoundError(f"trial {trial}: no traj_data.json there")
            traj, where = read_traj_json(file), str(file)
            layouts_dir = layouts_dir or default_layouts_dir(file.parents[3])
        else:
            raise TypeError(f"trial must be a trial folder or a traj_data dict, got {type(trial).__name__}")
        layouts = Path(layouts_dir)
        fp = self._floor_plan(traj, layouts, where)
        geometry = _map_geometry(traj, self._layout_store(layouts), where)
        goal, steps = _annotation(traj, annotation, where)
        return _Episode(self, fp, traj, geometry, goal, steps)

    def _layout_store(self, layouts: Path) -> LayoutStore:
        if layouts not in self._layout_stores:
            self._layout_stores[layouts] = LayoutStore(layouts)
        return self._layout_stores[layouts]

    def _floor_plan(self, traj: Mapping[str, Any], layouts: Path, where: str) -> FloorPlan:
        """The trial's room, read from ``layouts/FloorPlanN-synthetic.json`` (cached per file)."""
        try:
            number = int(traj["scene"]["scene_num"])
        except (KeyError, TypeError, ValueError):
            raise ValueError(f"{where}: scene.scene_num missing or not an integer") from None
        file = layouts / SYNTHETIC_FILE.format(number=number)
        if file not in self._floor_plans:
            if not file.is_file():
                raise FileNotFoundError(
                    f"{where}: no {file}; the environment runs trials written by generate_synthetic_alfred"
                )
            self._floor_plans[file] = floor_plan_from_json(json.loads(file.read_text(encoding="utf-8")))
        return self._floor_plans[file]


def parse_action(action: Any) -> tuple[str, str | None]:
    """``{"action": name or id, "object": class or id or None}`` -> (discrete action name, class or None).

    Raises ValueError naming the field and the value for anything outside the vocabularies.
    """
    if not isinstance(action, Mapping) or "action" not in action:
        raise ValueError(f"action must be a dict {{'action': ..., 'object': ...}}, got {action!r}")
    extra = sorted(set(action) - {"action", "object"})
    if extra:
        raise ValueError(f"action: unknown keys {extra}; expected 'action' and 'object'")
    a, o = action["action"], action.get("object")
    if isinstance(a, (int, np.integer)) and not isinstance(a, bool) and 0 <= int(a) < NUM_REAL_ACTIONS:
        name = ACTIONS[int(a)]
    elif isinstance(a, str) and API_TO_DISCRETE.get(a, a) in ACTION_TO_ID and a != ACTIONS[-1]:
        name = API_TO_DISCRETE.get(a, a)
    else:
        raise ValueError(
            f"action['action'] = {a!r} is not one of the 12 ALFRED low actions or {STOP_ACTION!r} "
            f"(names {list(ACTIONS[:NUM_REAL_ACTIONS])} or ids 0-{NUM_REAL_ACTIONS - 1})"
        )
    if o is None:
        return name, None
    if isinstance(o, (int, np.integer)) and not isinstance(o, bool) and 0 <= int(o) < len(OBJECTS):
        cls = OBJECTS[int(o)]
    elif isinstance(o, str) and o in OBJECT_TO_ID:
        cls = o
    else:
        raise ValueError(
            f"action['object'] = {o!r} is not in the 82-class object vocabulary (OBJECTS names or ids 0-81)"
        )
    return name, None if cls == NO_OBJECT else cls


def _map_geometry(traj: Mapping[str, Any], layouts: LayoutStore, where: str) -> dict[str, Any]:
    """The row fields the maps are made from, read as ``load_alfred`` reads them."""
    scene = traj["scene"]
    init = scene["init_action"]
    objects: dict[str, list] = {"class": [], "x": [], "z": []}
    for pose in scene["object_poses"]:
        objects["class"].append(pose["objectName"].split("_")[0])
        objects["x"].append(float(pose["position"]["x"]))
        objects["z"].append(float(pose["position"]["z"]))
    reachable, openable = layouts.get(scene["floor_plan"], where)
    return {
        "start_pose": {k: float(init[k]) for k in ("x", "z", "rotation", "horizon")},
        "reachable_positions": reachable,
        "object_positions": {k: objects[k] + openable[k] for k in objects},
    }


def _annotation(traj: Mapping[str, Any], index: Any, where: str) -> tuple[str, tuple[str, ...]]:
    anns = traj["turk_annotations"]["anns"]
    if not isinstance(index, int) or not 0 <= index < len(anns):
        raise ValueError(f"{where}: annotation must be an int in [0, {len(anns)}), got {index!r}")
    ann = anns[index]
    return ann["task_desc"].strip(), tuple(s.strip() for s in ann["high_descs"])


class _Episode:
    """The state of one episode: the world, the map, the counters and the last frame."""

    def __init__(
        self, env: SyntheticAlfredEnv, fp: FloorPlan, traj: Mapping[str, Any], geometry: dict, goal: str,
        steps: tuple[str, ...],
    ) -> None:  # fmt: skip
        scene, init = traj["scene"], traj["scene"]["init_action"]
        self.task_type, self.pddl = traj["task_type"], traj["pddl_params"]
        if self.task_type not in TASK_TYPES:
            raise ValueError(f"task_type {self.task_type!r} is not one of {list(TASK_TYPES)}")
        start = (
            round((init["x"] - fp.ox) / STEP_M),
            round((init["z"] - fp.oz) / STEP_M),
            round(init["rotation"] / 90) % 4,
        )
        if start[:2] not in fp.reachable:
            raise ValueError(f"scene.init_action: ({init['x']}, {init['z']}) is not a reachable position")
        things = things_from_poses(fp, scene["object_poses"])
        self.world = World(fp, things, start, np.random.default_rng(int(scene["random_seed"])))
        self.world.horizon = int(init["horizon"])
        self.task_id = traj.get("task_id", "")
        self.expert_length = len(traj.get("plan", {}).get("low_actions", []))
        self.goal, self.steps_text = goal, steps
        self.keys = env.observation_keys
        self.map = (
            EpisodeMap(geometry, env.map_object_classes, env.map_resolution) if OBS_MAP in self.keys else None
        )
        self.max_steps, self.max_failures = env.max_steps, env.max_failures
        self.failures = self.steps = self.path_length = 0
        self.done, self.end_reason = False, ""
        self.last: dict[str, Any] = {
            "action": None,
            "object": None,
            "object_id": None,
            "action_success": True,
            "error": None,
        }
        self._moved()
        met, total = goal_conditions(self.task_type, self.world, self.pddl)
        self.goal_met_at_start = met == total

    def _moved(self) -> None:
        """After a change of the world: the pose and the map now, the frame when it is next asked for."""
        w = self.world
        x, z = w.position
        self.pose = np.array([x, z, 90.0 * w.state[2], float(w.horizon)], dtype=np.float32)
        self._frame: np.ndarray | None = None
        if self.map is not None:
            self.semantic_map = self.map.observe(x, z, 90.0 * w.state[2], float(w.horizon))

    @property
    def frame(self) -> np.ndarray:
        """The current frame, drawn the first time it is asked for after a change."""
        if self._frame is None:
            self._frame = np.asarray(render_image(self.world), dtype=np.uint8)
        return self._frame

    def observation(self) -> dict[str, Any]:
        """The observation dict, the environment's ``observation_keys`` (copies, so callers may keep them)."""
        out: dict[str, Any] = {"goal": self.goal, "instructions": self.steps_text, "pose": self.pose.copy()}
        if OBS_FRAME in self.keys:
            out[OBS_FRAME] = self.frame.copy()
        if OBS_MAP in self.keys:
            out[OBS_MAP] = self.semantic_map.copy()
        return {k: out[k] for k in self.keys}

    def info(self) -> dict[str, Any]:
        """The info dict (class docstring of SyntheticAlfredEnv)."""
        met, total = goal_conditions(self.task_type, self.world, self.pddl)
        return {
            **self.last,
            "failures": self.failures,
            "steps": self.steps,
            "path_length": self.path_length,
            "expert_length": self.expert_length,
            "goal_conditions_met": met,
            "goal_conditions_total": total,
            "success": met == total,
            "goal_met_at_start": self.goal_met_at_start,
            "task_type": self.task_type,
            "task_id": self.task_id,
        }

    def step(self, name: str, cls: str | None) -> tuple[dict[str, Any], float, bool, bool, dict[str, Any]]:
        """Apply a parsed action; failures are counted, limits end the episode."""
        self.steps += 1
        self.last = {"action": name, "object": cls, "object_id": None, "action_success": True, "error": None}
        if name == STOP_ACTION:
            self.done, self.end_reason = True, "the agent stopped"
        else:
            self.path_length += 1
            try:
                self._act(name, cls)
                self._moved()
            except ActionFailed as failure:
                self.failures += 1
                self.last.update(action_success=False, error=failure.reason)
        truncated = False
        if not self.done and (self.failures >= self.max_failures or self.path_length >= self.max_steps):
            self.done, truncated = True, True
            self.end_reason = (
                f"{self.failures} failed actions"
                if self.failures >= self.max_failures
                else f"{self.path_length} actions"
            )
        info = self.info()
        reward = 1.0 if self.done and info["success"] else 0.0
        return self.observation(), reward, name == STOP_ACTION, truncated, info

    def _act(self, name: str, cls: str | None) -> None:
        if name in NAVIGATION:
            NAVIGATION[name](self.world)
            return
        assert name in INTERACTION_ACTIONS
        if cls is None:
            raise ActionFailed(f"{name} needs an object class")
        inst = resolve(self.world, cls)
        self.last["object_id"] = inst.oid
        self.last["object_id"] = interact(self.world, name, inst)
