"""The synthetic world as a gymnasium environment.

The expert's recorded actions replayed in it succeed with every goal condition met and reproduce the dataset's
raw frames and maps exactly; failed actions are counted and change nothing; bad input is refused before
anything changes.
"""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pytest
from liam_hf.processing.processing_liam import ACTION_TO_ID, INTERACTION_ACTIONS, OBJECT_TO_ID, STOP_ACTION
from PIL import Image

from liam_hf.data import load_alfred, semantic_maps
from liam_hf.synthetic import SyntheticAlfredEnv, generate_synthetic_alfred
from liam_hf.synthetic.env import MAX_FAILURES, MAX_STEPS, OBS_ALWAYS

#: 13 trials whose valid splits hold every task type, sliced pick-and-place included (asserted below).
DATA = {"seed": 10, "num_train": 1, "num_valid": 6, "num_floor_plans": 2, "num_unseen_floor_plans": 2}
VALID = ("valid_seen", "valid_unseen")
MAP_CLASSES = ("CounterTop", "Fridge", "SideTable", "Mug", "Apple")


@pytest.fixture(scope="session")
def world_data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return generate_synthetic_alfred(tmp_path_factory.mktemp("env") / "data", **DATA)


def _trials(root: Path) -> list[Path]:
    return sorted(t for s in VALID for t in (root / "json_2.1.0" / s).glob("*/trial_*"))


def _expert_actions(traj: dict) -> list[dict]:
    """The recorded low actions as environment actions: the discrete name and the step's object class."""
    out = []
    for low in traj["plan"]["low_actions"]:
        name, api = low["discrete_action"]["action"], low["api_action"]
        oid = (api.get("receptacleObjectId") or api.get("objectId")) if name in INTERACTION_ACTIONS else None
        out.append({"action": name, "object": oid.split("|")[0] if oid else None, "id": oid})
    return out


def _frame(trial: Path, traj: dict, k: int) -> np.ndarray:
    with Image.open(trial / "raw_images" / traj["images"][k]["image_name"]) as im:
        return np.asarray(im)


@pytest.fixture(scope="session")
def replays(world_data: Path) -> list[dict]:
    """Every valid trial replayed once, with what each test checks recorded per step."""
    env = SyntheticAlfredEnv(map_object_classes=MAP_CLASSES)
    rows = {r["trial"].split("/")[-1]: r for s in VALID for r in load_alfred(world_data / "json_2.1.0", s)}
    out = []
    for trial in _trials(world_data):
        traj = json.loads((trial / "traj_data.json").read_text())
        maps = semantic_maps(rows[trial.name], object_classes=MAP_CLASSES)
        obs, info = env.reset(options={"trial": trial})
        rec = {"trial": trial, "traj": traj, "start": info, "frames": [], "maps": [], "ids": [], "infos": []}
        rec["frames"].append(
            np.array_equal(obs["rgb"], _frame(trial, traj, 0)) and (env.render() == obs["rgb"]).all()
        )
        rec["maps"].append(np.array_equal(obs["semantic_map"], maps[0]))
        for k, a in enumerate(_expert_actions(traj)):
            obs, reward, terminated, truncated, info = env.step(
                {"action": a["action"], "object": a["object"]}
            )
            rec["infos"].append((reward, terminated, truncated, info))
            rec["frames"].append(np.array_equal(obs["rgb"], _frame(trial, traj, k + 1)))
            rec["maps"].append(np.array_equal(obs["semantic_map"], maps[k + 1]))
            rec["ids"].append((info["object_id"], a["id"]))
        rec["stop"] = env.step({"action": STOP_ACTION, "object": None})
        out.append(rec)
    return out


def test_the_fixture_covers_every_task_type(replays: list[dict]) -> None:
    kinds = {
        r["traj"]["task_type"] + ("/sliced" if r["traj"]["pddl_params"]["object_sliced"] else "")
        for r in replays
    }
    assert kinds >= {"pick_and_place_simple", "pick_and_place_simple/sliced", "pick_two_obj_and_place",
                     "look_at_obj_in_light", "pick_heat_then_place_in_recep", "pick_cool_then_place_in_recep",
                     "pick_clean_then_place_in_recep"}  # fmt: skip


def test_expert_replay_succeeds_with_every_goal_condition(replays: list[dict]) -> None:
    for r in replays:
        assert (
            not r["start"]["success"]
            and r["start"]["goal_conditions_met"] < r["start"]["goal_conditions_total"]
        )
        assert all(info["action_success"] for _, _, _, info in r["infos"]), r["trial"]
        assert not any(term or trunc for _, term, trunc, _ in r["infos"])
        _obs, reward, terminated, truncated, info = r["stop"]
        assert terminated and not truncated and reward == 1.0, r["trial"]
        assert info["success"] and info["goal_conditions_met"] == info["goal_conditions_total"] >= 1
        n = len(r["traj"]["plan"]["low_actions"])
        assert info["failures"] == 0 and info["path_length"] == info["expert_length"] == n
        assert info["steps"] == n + 1


def test_classes_resolve_to_the_instances_the_expert_used(replays: list[dict]) -> None:
    for r in replays:
        for got, want in r["ids"]:
            assert got == want, r["trial"]


def test_rendered_frames_equal_the_raw_frames_pixel_for_pixel(replays: list[dict]) -> None:
    for r in replays:
        assert len(r["frames"]) == len(r["traj"]["images"]) and all(r["frames"]), r["trial"]


def test_maps_equal_semantic_maps_of_the_dataset_row(replays: list[dict]) -> None:
    for r in replays:
        assert all(r["maps"]), r["trial"]


def _replay(env: SyntheticAlfredEnv, trial: Path, skip: set[str]) -> dict:
    """Replay the expert's actions except those named in ``skip``; the info after <<stop>>."""
    traj = json.loads((trial / "traj_data.json").read_text())
    env.reset(options={"trial": trial})
    for a in _expert_actions(traj):
        if a["action"] not in skip:
            env.step({"action": a["action"], "object": a["object"]})
    return env.step({"action": STOP_ACTION})[-1]


@pytest.mark.parametrize(
    ("task", "skip", "met"),
    [
        ("pick_heat_then_place_in_recep", {"ToggleObjectOn", "ToggleObjectOff"}, 1),  # in place, never heated
        (
            "pick_clean_then_place_in_recep",
            {"ToggleObjectOn", "ToggleObjectOff"},
            1,
        ),  # in place, never washed
        ("look_at_obj_in_light", {"ToggleObjectOn"}, 1),  # holds it, lamp off
    ],
)
def test_goal_conditions_need_the_state_change(world_data: Path, task: str, skip: set[str], met: int) -> None:
    trial = next(t for t in _trials(world_data) if t.parent.name.startswith(task))
    info = _replay(SyntheticAlfredEnv(), trial, skip)
    assert not info["success"] and info["goal_conditions_met"] == met < info["goal_conditions_total"]


def _snapshot(env: SyntheticAlfredEnv) -> tuple:
    ep = env._episode
    return copy.deepcopy((ep.world.state, ep.world.horizon, ep.world.held, ep.world.opened, ep.world.on,
                          ep.world.things, ep.world.rng.bit_generator.state, ep.failures, ep.steps,
                          ep.path_length, ep.done, ep.frame, ep.semantic_map, ep.map.seen))  # fmt: skip


def _same(a: tuple, b: tuple) -> bool:
    return all(
        np.array_equal(x, y) if isinstance(x, np.ndarray) else x == y for x, y in zip(a, b, strict=True)
    )


@pytest.fixture
def env(world_data: Path) -> SyntheticAlfredEnv:
    env = SyntheticAlfredEnv(_trials(world_data)[0])
    env.reset()
    return env


@pytest.mark.parametrize(
    ("action", "match"),
    [
        ({"action": "Jump"}, r"action\['action'\] = 'Jump' is not one of the 12 ALFRED low actions"),
        ({"action": "<<pad>>"}, r"'<<pad>>' is not one of"),
        ({"action": 13}, r"action\['action'\] = 13 is not one of"),
        ({"action": True}, r"action\['action'\] = True"),
        (
            {"action": "PickupObject", "object": "Spaceship"},
            r"action\['object'\] = 'Spaceship' is not in the 82-class",
        ),
        ({"action": "PickupObject", "object": 82}, r"action\['object'\] = 82 is not in the 82-class"),
        ({"action": "PickupObject", "object": -1}, r"action\['object'\] = -1"),
        ({"action": "MoveAhead_25", "mask": None}, r"unknown keys \['mask'\]"),
        ("MoveAhead_25", r"action must be a dict"),
    ],
)
def test_bad_actions_are_refused_and_change_nothing(
    env: SyntheticAlfredEnv, action: object, match: str
) -> None:
    env.step({"action": "RotateLeft_90"})
    before = _snapshot(env)
    with pytest.raises(ValueError, match=match):
        env.step(action)
    assert _same(before, _snapshot(env))


def test_step_after_the_end_or_before_reset_is_an_error(env: SyntheticAlfredEnv, world_data: Path) -> None:
    env.step({"action": STOP_ACTION})
    before = _snapshot(env)
    with pytest.raises(RuntimeError, match=r"step\(\) after the episode ended \(the agent stopped\)"):
        env.step({"action": "MoveAhead_25"})
    assert _same(before, _snapshot(env))
    with pytest.raises(RuntimeError, match=r"step\(\) before reset\(\)"):
        SyntheticAlfredEnv(_trials(world_data)[0]).step({"action": "MoveAhead_25"})


def _fail(env: SyntheticAlfredEnv, action: dict, error: str) -> dict:
    """Take an action that must fail: nothing but the counters changes."""
    before = _snapshot(env)
    _obs, _reward, _term, _trunc, info = env.step(action)
    assert not info["action_success"] and error in info["error"], info
    after = _snapshot(env)
    assert _same(before[:7] + before[11:], after[:7] + after[11:])  # world, frame and map unchanged
    assert after[7] == before[7] + 1 and info["failures"] == after[7]
    return info


def test_failed_actions_are_reported_counted_and_end_the_episode_at_ten(env: SyntheticAlfredEnv) -> None:
    for _ in range(40):  # walk into a wall
        info = env.step({"action": "MoveAhead_25"})[-1]
        if not info["action_success"]:
            break
    assert info["error"].startswith("blocked") and info["failures"] == 1
    _fail(env, {"action": "PickupObject", "object": "Toilet"}, "no visible Toilet within 1.5 m")
    _fail(env, {"action": "PickupObject", "object": None}, "PickupObject needs an object class")
    _fail(env, {"action": "PutObject", "object": OBJECT_TO_ID["Toilet"]}, "no visible Toilet")
    while env._episode.world.horizon > -30:
        assert env.step({"action": "LookUp_15"})[-1]["action_success"]
    _fail(env, {"action": "LookUp_15"}, "horizon stays within [-30, 60] degrees")
    while env._episode.failures < MAX_FAILURES - 1:
        _fail(env, {"action": ACTION_TO_ID["ToggleObjectOn"], "object": "Toilet"}, "no visible Toilet")
    _obs, reward, terminated, truncated, info = env.step({"action": "CloseObject", "object": "Toilet"})
    assert truncated and not terminated and reward == 0.0 and info["failures"] == MAX_FAILURES
    with pytest.raises(RuntimeError, match="after the episode ended \\(10 failed actions\\)"):
        env.step({"action": STOP_ACTION})


def test_closed_receptacles_hold_their_contents(world_data: Path) -> None:
    """Into a closed receptacle nothing goes; what is in one cannot be seen or taken."""
    trial = next(t for t in _trials(world_data) if t.parent.name.startswith("pick_cool_then_place_in_recep"))
    traj = json.loads((trial / "traj_data.json").read_text())
    acts = _expert_actions(traj)
    env = SyntheticAlfredEnv(trial)
    env.reset()
    k = next(i for i, a in enumerate(acts) if a["action"] == "OpenObject" and a["object"] == "Fridge")
    for a in acts[:k]:
        env.step({"action": a["action"], "object": a["object"]})
    info = _fail(env, {"action": "PutObject", "object": "Fridge"}, "Fridge is closed")
    assert info["object_id"] == acts[k]["id"]
    for a in acts[k : k + 3]:  # open, put, close
        assert env.step({"action": a["action"], "object": a["object"]})[-1]["action_success"]
    _fail(env, {"action": "PickupObject", "object": traj["pddl_params"]["object_target"]}, "no visible")
    _fail(env, {"action": "CloseObject", "object": "Fridge"}, "already closed")


def test_the_step_limit_truncates(world_data: Path) -> None:
    assert (MAX_STEPS, MAX_FAILURES) == (1000, 10) and SyntheticAlfredEnv().max_steps == 1000
    env = SyntheticAlfredEnv(_trials(world_data)[0], max_steps=3)
    env.reset()
    outcomes = [env.step({"action": "RotateLeft_90"})[2:4] for _ in range(3)]
    assert outcomes == [(False, False), (False, False), (False, True)]


def test_a_traj_data_dict_plays_like_its_folder(world_data: Path) -> None:
    trial = _trials(world_data)[-1]
    traj = json.loads((trial / "traj_data.json").read_text())
    a, b = SyntheticAlfredEnv(), SyntheticAlfredEnv(layouts_dir=world_data / "layouts")
    oa, _ = a.reset(options={"trial": trial, "annotation": 1})
    ob, _ = b.reset(options={"trial": traj, "annotation": 1})
    for act in _expert_actions(traj)[:6]:
        for key in ("rgb", "pose", "semantic_map"):
            assert np.array_equal(oa[key], ob[key])
        assert oa["goal"] == ob["goal"] == traj["turk_annotations"]["anns"][1]["task_desc"].strip()
        step = {"action": act["action"], "object": act["object"]}
        oa, ob = a.step(step)[0], b.step(step)[0]
    with pytest.raises(ValueError, match="a traj_data dict needs layouts_dir="):
        SyntheticAlfredEnv().reset(options={"trial": traj})
    with pytest.raises(ValueError, match=r"annotation must be an int in \[0, 3\), got 5"):
        a.reset(options={"trial": trial, "annotation": 5})
    with pytest.raises(ValueError, match=r"unknown keys \['seed'\]"):
        a.reset(options={"trial": trial, "seed": 1})


def test_a_goal_that_holds_at_the_start_is_reported(world_data: Path) -> None:
    """A trial whose goal another instance already satisfies says so in info at reset.

    ALFRED's sampler refuses such tasks; the generated trials of the fixture have none.
    """
    env = SyntheticAlfredEnv(layouts_dir=world_data / "layouts", render_mode=None)
    for trial in _trials(world_data):
        assert env.reset(options={"trial": trial})[1]["goal_met_at_start"] is False
    trial = next(t for t in _trials(world_data) if t.parent.name.startswith("pick_and_place_simple"))
    traj = json.loads((trial / "traj_data.json").read_text())
    env.reset(options={"trial": traj})
    world = env._episode.world
    target = next(t for t in world.things if t.cls == traj["pddl_params"]["object_target"])
    traj["pddl_params"]["parent_target"] = world.fp.recep(target.parent).cls  # where it already is
    _, info = env.reset(options={"trial": traj})
    assert info["goal_met_at_start"] is True and info["success"] is True
    assert env.step({"action": "<<stop>>"})[4]["goal_met_at_start"] is True


def test_observations_and_actions_fit_the_declared_spaces(world_data: Path) -> None:
    env = SyntheticAlfredEnv(_trials(world_data)[0], map_object_classes=("Fridge",))
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    assert obs["rgb"].shape == (300, 300, 3) and obs["semantic_map"].shape == (5, 60, 60)
    assert obs["pose"].dtype == np.float32 and obs["pose"].shape == (4,)
    env.action_space.seed(0)
    for _ in range(8):
        obs, _, terminated, truncated, _ = env.step(env.action_space.sample())
        assert env.observation_space.contains(obs)
        if terminated or truncated:
            obs, _ = env.reset()


def test_an_environment_without_frame_and_map_plays_the_same_and_draws_only_on_render(
    world_data: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """`observation_keys` leaves out the frame and the map: same infos, no drawing until `render()`."""
    import liam_hf.synthetic.env as env_module

    drawn = []
    render_image = env_module.render_image
    monkeypatch.setattr(env_module, "render_image", lambda w: drawn.append(1) or render_image(w))
    trial = _trials(world_data)[0]
    full, blind = SyntheticAlfredEnv(trial), SyntheticAlfredEnv(trial, observation_keys=OBS_ALWAYS)
    assert set(blind.observation_space.spaces) == set(OBS_ALWAYS)
    assert full.reset()[1] == blind.reset()[1]
    assert blind._episode.map is None
    rng = np.random.default_rng(0)
    for _ in range(12):
        if full._episode.done:
            break
        action = {"action": int(rng.integers(12)), "object": int(rng.integers(1, 82))}
        drawn.clear()
        out_full, out_blind = full.step(action), blind.step(action)
        assert len(drawn) == (1 if out_full[4]["action_success"] else 0)  # the full env's frame only
        assert out_full[1:] == out_blind[1:]
        assert set(out_blind[0]) == set(OBS_ALWAYS)
        assert all(np.array_equal(out_full[0][k], out_blind[0][k]) for k in ("pose", "goal", "instructions"))
        assert np.array_equal(blind.render(), out_full[0]["rgb"])


def test_observation_keys_outside_the_observation_are_refused() -> None:
    with pytest.raises(ValueError, match=r"observation_keys must be a subset of \('rgb', "):
        SyntheticAlfredEnv(observation_keys=("rgb", "depth"))
