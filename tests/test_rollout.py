"""Closed-loop rollouts: ALFRED's success metrics, the batched loop, the policies and rollouts.json."""

from __future__ import annotations

import io
import json
import sys

import numpy as np
import pytest
import torch
from conftest import Terminal, tiny_liam_config
from liam_hf.modeling.modeling_liam import LiamForActionPrediction
from liam_hf.processing.processing_liam import INTERACTION_ACTIONS, LiamProcessor

from liam_hf.agent import AgentStep, LiamAgent
from liam_hf.evaluation.policies import (
    BatchPolicy,
    Decision,
    ExpertPolicy,
    HistoryPolicy,
    LiamPolicy,
    RandomPolicy,
    Trial,
)
from liam_hf.evaluation.rollout import (
    END_REASONS,
    ROLLOUTS_FORMAT,
    EpisodeRecord,
    rollout_results,
    run_policy,
    success_metrics,
    write_rollouts,
)

# --- a small stand-in environment with the gymnasium interface -------------------------------------


class LineEnv:
    """Goal conditions = the expert's interactions, to be done in order; any other interaction fails.

    Navigation always succeeds. Terminated at <<stop>>, truncated after 10 failures or `max_steps` steps
    (SyntheticAlfredEnv's info keys and limits).
    """

    def __init__(self, max_steps: int = 1000) -> None:
        self.max_steps = max_steps
        self.trial = None

    def _obs(self) -> dict:
        rng = np.random.default_rng(len(self.done) + 7 * self.steps)
        return {
            "rgb": rng.integers(0, 256, (48, 48, 3), dtype=np.uint8),
            "semantic_map": rng.random((4, 120, 120), dtype=np.float32),
            "goal": self.trial["goal"],
            "instructions": self.trial["steps"],
        }

    def _info(self, failed: bool) -> dict:
        total = len(self.trial["goals"])
        return {
            "action_success": not failed,
            "error": "not the next goal" if failed else None,
            "failures": self.failures,
            "goal_conditions_met": len(self.done),
            "goal_conditions_total": total,
            "success": len(self.done) == total,
        }

    def reset(self, seed=None, options=None):
        self.trial, self.done, self.failures, self.steps, self.over = options["trial"], [], 0, 0, False
        return self._obs(), self._info(False)

    def step(self, action):
        assert not self.over, "step after the episode ended"
        name, obj = action["action"], action.get("object")
        self.steps += 1
        failed = False
        if name in INTERACTION_ACTIONS:
            goals = self.trial["goals"]
            if len(self.done) < len(goals) and goals[len(self.done)] == (name, obj):
                self.done.append((name, obj))
            else:
                failed = True
                self.failures += 1
        terminated = name == "<<stop>>"
        truncated = not terminated and (self.failures >= 10 or self.steps >= self.max_steps)
        self.over = terminated or truncated
        return self._obs(), 0.0, terminated, truncated, self._info(failed)

    def close(self) -> None:
        pass


EXPERTS = [
    (
        "pick_and_place_simple",
        ["RotateLeft_90", "MoveAhead_25", "PickupObject", "MoveAhead_25", "PutObject", "<<stop>>"],
        [None, None, "Apple", None, "Fridge", None],
    ),
    (
        "look_at_obj_in_light",
        ["MoveAhead_25", "PickupObject", "ToggleObjectOn", "<<stop>>"],
        [None, "Book", "DeskLamp", None],
    ),
    (
        "pick_heat_then_place_in_recep",
        ["LookDown_15", "OpenObject", "PickupObject", "CloseObject", "RotateRight_90", "MoveAhead_25",
         "MoveAhead_25", "<<stop>>"],
        [None, "Fridge", "Egg", "Fridge", None, None, None, None],
    ),
]  # fmt: skip


def make_trials(n: int = 5) -> list[Trial]:
    trials = []
    for i in range(n):
        task_type, actions, objects = EXPERTS[i % len(EXPERTS)]
        goals = [(a, o) for a, o in zip(actions, objects, strict=True) if a in INTERACTION_ACTIONS]
        env_trial = {"goal": f"Task number {i}.", "steps": ["Go.", "Do it."] * (1 + i % 2), "goals": goals}
        trials.append(
            Trial(
                f"task_{i}/trial_{i}",
                f"trial_{i}",
                task_type,
                "valid_unseen",
                tuple(actions),
                tuple(objects),
                env_trial,
            )
        )
    return trials


def record(
    expert_length: int, path: int, success: bool, met: int, total: int, task_type: str = "a"
) -> EpisodeRecord:
    r = EpisodeRecord("t", "t", task_type, "valid_seen", "p", expert_length)
    r.actions = ["MoveAhead_25"] * path + ["<<stop>>"]
    r.goal_conditions_met, r.goal_conditions_total, r.success, r.end = met, total, success, "stop"
    return r


# --- metrics -------------------------------------------------------------------------------------


def test_success_metrics_follow_alfreds_definitions():
    records = [
        record(10, 10, True, 2, 2, "a"),  # expert-length success: weight 1
        record(10, 40, True, 2, 2, "a"),  # 4x the expert's path: PLW score 10/40
        record(30, 5, False, 1, 4, "b"),  # shorter than the expert: weight 1
    ]
    m = success_metrics(records)
    assert m["success_rate"] == pytest.approx(2 / 3)
    assert m["goal_condition_rate"] == pytest.approx(5 / 8)  # summed over episodes, not averaged
    assert m["plw_success_rate"] == pytest.approx((1 * 10 + 0.25 * 10 + 0) / 50)
    assert m["plw_goal_condition_rate"] == pytest.approx((1 * 10 + 0.25 * 10 + 0.25 * 30) / 50)
    assert m["mean_path_length"] == pytest.approx(55 / 3) and m["ends"]["stop"] == 3
    assert m["per_task_type"]["a"]["success_rate"] == 1.0 and m["per_task_type"]["b"]["num_episodes"] == 1
    assert records[1].path_length == 40  # <<stop>> is not counted


def test_episodes_whose_goal_held_at_the_start_are_counted_and_left_out_of_sr_star():
    trivial = record(10, 0, True, 1, 1)
    trivial.goal_met_at_start = True
    m = success_metrics([trivial, record(10, 10, True, 2, 2), record(10, 5, False, 0, 2)])
    assert m["success_rate"] == pytest.approx(2 / 3) and m["goal_met_at_start"] == 1
    assert m["success_rate_goal_unmet_at_start"] == pytest.approx(1 / 2)


# --- the loop with the baseline policies -----------------------------------------------------------


def test_expert_replay_succeeds_with_expert_path_lengths():
    trials = make_trials(5)
    records = run_policy(ExpertPolicy(), trials, LineEnv, num_envs=2, progress_bar=False)
    m = success_metrics(records)
    assert m["success_rate"] == 1.0 and m["goal_condition_rate"] == 1.0 and m["plw_success_rate"] == 1.0
    for r, t in zip(records, trials, strict=True):
        assert r.trial_id == t.trial_id and r.actions == list(t.expert_actions) and r.end == "stop"
        assert r.path_length == r.expert_length == len(t.expert_actions) - 1


@pytest.mark.parametrize("make_policy", [RandomPolicy, lambda: RandomPolicy(seed=3)])
def test_random_policy_is_reproducible_and_independent_of_the_batching(make_policy):
    trials = make_trials(6)
    one = run_policy(make_policy(), trials, LineEnv, num_envs=1, progress_bar=False)
    batched = run_policy(make_policy(), trials, LineEnv, num_envs=4, progress_bar=False)
    assert [r.to_json() for r in one] == [r.to_json() for r in batched]
    assert success_metrics(one)["success_rate"] < 0.5
    assert all(r.end in END_REASONS for r in one)


def test_progress_bars_draw_on_a_terminal_only(monkeypatch):
    """progress_bar=True draws on a terminal and leaves a log or pipe clean; False draws nowhere."""
    for stream, progress_bar, drawn in ((Terminal(), True, True), (io.StringIO(), True, False),
                                        (Terminal(), False, False)):  # fmt: skip
        monkeypatch.setattr(sys, "stderr", stream)
        run_policy(ExpertPolicy(), make_trials(2), LineEnv, num_envs=2, progress_bar=progress_bar)
        assert ("expert: 100%" in stream.getvalue()) is drawn, (progress_bar, drawn)


def test_history_policy_uses_its_own_actions_and_the_most_frequent_object():
    actions = [list(a) for _, a, _ in EXPERTS]
    objects = [list(o) for _, _, o in EXPERTS]
    policy = HistoryPolicy.fit(actions, objects, order=2)
    assert policy.name == "last_2_actions" and policy.object_for["PickupObject"] in {"Apple", "Book", "Egg"}
    assert (
        policy.object_for["OpenObject"] == "Fridge" and policy.object_for["SliceObject"] == "Fridge"
    )  # overall
    records = run_policy(
        policy, make_trials(3), lambda: LineEnv(max_steps=30), num_envs=3, progress_bar=False
    )
    # blind to the trial: every episode takes the same actions
    assert records[0].actions[:5] == records[1].actions[:5]
    with pytest.raises(ValueError, match="train episode 0: 2 actions but 1 objects"):
        HistoryPolicy.fit([["MoveAhead", "<<stop>>"]], [[None]], order=1)


def test_step_limit_failure_limit_and_their_end_reasons():
    class Always(BatchPolicy):
        def __init__(self, decision):
            super().__init__()
            self.decision = decision

        def act(self, observations):
            return [self.decision] * len(observations)

    walk = run_policy(
        Always(Decision("MoveAhead_25")), make_trials(2), lambda: LineEnv(max_steps=7), progress_bar=False
    )
    assert [r.end for r in walk] == ["max_steps"] * 2 and walk[0].path_length == 7
    fail = run_policy(Always(Decision("PickupObject", "Vase")), make_trials(2), LineEnv, progress_bar=False)
    assert fail[0].end == "failures" and len(fail[0].failures) == 10
    assert fail[0].failures[0] == {
        "step": 0,
        "action": "PickupObject",
        "object": "Vase",
        "reason": "not the next goal",
    }


# --- LIAM through the same loop -------------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny_liam():
    torch.manual_seed(0)
    model = LiamForActionPrediction(
        tiny_liam_config(initializer_range=0.2, max_position_embeddings=64)
    ).eval()
    return model, LiamProcessor.from_config(model.config)


def test_liam_policy_batched_equals_one_episode_at_a_time(tiny_liam):
    model, processor = tiny_liam
    trials = make_trials(4)

    def env() -> LineEnv:
        return LineEnv(max_steps=8)

    one = run_policy(LiamPolicy(LiamAgent(model, processor)), trials, env, num_envs=1, progress_bar=False)
    batched = run_policy(LiamPolicy(LiamAgent(model, processor)), trials, env, num_envs=3, progress_bar=False)
    assert [r.to_json() for r in one] == [r.to_json() for r in batched]
    assert all(r.policy == "liam" and 1 <= len(r.actions) <= 8 for r in one)


def test_obstruction_evasion_changes_nothing_while_every_frame_changes(tiny_liam):
    model, processor = tiny_liam
    trials = make_trials(4)

    def env() -> LineEnv:
        return LineEnv(max_steps=8)  # a new frame after every step

    plain = run_policy(LiamPolicy(LiamAgent(model, processor)), trials, env, num_envs=2, progress_bar=False)
    evading = LiamPolicy(LiamAgent(model, processor), "liam_evade", evade_obstructions=True)
    evaded = run_policy(evading, trials, env, num_envs=3, progress_bar=False)
    assert [r.actions for r in plain] == [r.actions for r in evaded]
    assert [r.objects for r in plain] == [r.objects for r in evaded]


def test_obstruction_evasion_rules_out_what_left_the_frame_unchanged():
    """Same frame after an action: the model's next best action instead, adding up; a new frame resets."""
    from liam_hf.evaluation.policies import _Evasion

    logits = torch.full((14,), -5.0)
    logits[[4, 2, 0]] = torch.tensor([3.0, 2.0, 1.0])  # MoveAhead, then RotateLeft, then LookDown
    step = AgentStep("MoveAhead_25", logits, "NoObject", 0.0, 0, action_id=4)
    wall, elsewhere = np.zeros((4, 4, 3), np.uint8), np.ones((4, 4, 3), np.uint8)
    evasion = _Evasion()
    assert [evasion.choose(wall, step) for _ in range(3)] == [4, 2, 0]
    assert evasion.choose(elsewhere, step) == 4


def test_obstruction_evasion_needs_a_model_that_reads_frames():
    model = LiamForActionPrediction(tiny_liam_config(use_images=False, use_map=False))
    with pytest.raises(ValueError, match="evade_obstructions compares frames"):
        LiamPolicy(LiamAgent(model, LiamProcessor.from_config(model.config)), evade_obstructions=True)


def test_an_episode_ends_when_the_policy_has_no_steps_left(tiny_liam):
    model, processor = tiny_liam

    class Walker(LiamPolicy):  # LIAM's step budget (its position table), but always walking
        def act(self, observations):
            super().act(observations)
            return [Decision("MoveAhead_25")] * len(observations)

    agent = LiamAgent(model, processor)
    records = run_policy(Walker(agent), make_trials(3), LineEnv, num_envs=3, progress_bar=False)
    for r, trial in zip(records, make_trials(3), strict=True):
        agent.reset([trial.env_trial["goal"], *trial.env_trial["steps"]])
        assert r.end == "model_context" and r.path_length == agent.steps_left()[0]
    assert len({r.path_length for r in records}) > 1  # instructions of different lengths, different budgets


# --- output ---------------------------------------------------------------------------------------


def test_rollouts_json_schema_and_table(tmp_path):
    trials = make_trials(4)
    by_split = {
        "valid_unseen": {
            "expert": run_policy(ExpertPolicy(), trials, LineEnv, progress_bar=False),
            "random": run_policy(RandomPolicy(), trials, LineEnv, progress_bar=False),
        }
    }
    path = write_rollouts(rollout_results(by_split), {"data_source": "somewhere"}, tmp_path / "out")
    payload = json.loads(path.read_text())
    assert payload["format"] == ROLLOUTS_FORMAT and payload["settings"] == {"data_source": "somewhere"}
    entry = payload["results"]["valid_unseen"]["expert"]
    assert set(entry) == {"metrics", "episodes"} and entry["metrics"]["success_rate"] == 1.0
    episode = entry["episodes"][0]
    assert set(episode) == {
        "trial_id", "task_id", "task_type", "split", "policy", "actions", "objects", "failures",
        "goal_conditions_met", "goal_conditions_total", "success", "goal_met_at_start", "path_length",
        "expert_length", "end",
    }  # fmt: skip
    assert len(episode["actions"]) == len(episode["objects"]) and episode["actions"][-1] == "<<stop>>"
    assert episode["objects"][2] == "Apple" and episode["objects"][0] is None
    table = (tmp_path / "out" / "rollouts.md").read_text()
    assert "| expert | 100.0 | 100.0 | 100.0 | 100.0 |" in table and "| random |" in table
    assert "| pick_and_place_simple | 2 |" in table
    assert not list((tmp_path / "out").glob(".*tmp*"))


# --- `liam rollout`: bad input is refused before any work -------------------------------------------------


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--policies", "liam", "dance"], "policies: expected distinct names of"),
        (["--policies", "expert", "expert"], "policies: expected distinct names"),
        (["--temperature", "0", "--sample"], "temperature: expected > 0; got 0.0"),
        (["--num_envs", "0"], "num_envs: expected >= 1; got 0"),
        (["--max_episodes", "0"], "max_episodes: expected >= 1"),
        (["--ngram_orders", "0"], "ngram_orders: expected orders >= 1"),
        (["--splits"], "splits: expected at least one split"),
        (["--policies", "expert", "--data_source", "none"], "data_source: not set"),
        (["--data_source", "d"], "model_path: not set"),
        (["--num_envs", "two"], "invalid int value: 'two'"),
    ],
)
def test_rollout_cli_refuses_bad_options(args, message, capsys):
    from liam_hf.commands.cli import main

    base = ["rollout", "--model_path", "m", "--data_source", "d"]
    if "--data_source" in args and args[args.index("--data_source") + 1] == "d":
        base = ["rollout"]  # model_path left unset
    with pytest.raises(SystemExit) as exc:
        main(base + args)
    assert exc.value.code == 2
    assert message in capsys.readouterr().err


def test_rollout_refuses_data_it_cannot_play(tmp_path, capsys):
    from liam_hf.commands.cli import main

    (tmp_path / "shards").mkdir()
    with pytest.raises(SystemExit):
        main(["rollout", "--policies", "expert", "--data_source", str(tmp_path / "shards")])
    assert "not an ALFRED json_2.1.0 folder" in capsys.readouterr().err


# --- `liam predict --leaderboard_output`: ALFRED's leaderboard file --------------------------------------


def test_leaderboard_json_lists_actions_and_interaction_objects_per_annotation():
    from liam_hf.evaluation.leaderboard import leaderboard_json

    seen = {
        "trial_a:0": [("MoveAhead_25", "Apple"), ("PickupObject", "Apple"), ("<<stop>>", "NoObject")],
        "trial_a:1": [("<<stop>>", "NoObject")],
    }
    out = leaderboard_json({"tests_seen": seen, "tests_unseen": {"trial_b": [("RotateLeft_90", None)]}})
    assert out == {
        "tests_seen": [
            {
                "trial_a": [
                    {"action": "MoveAhead_25", "object": None},
                    {"action": "PickupObject", "object": "Apple"},
                ]
            },
            {"trial_a": []},
        ],
        "tests_unseen": [{"trial_b": [{"action": "RotateLeft_90", "object": None}]}],
    }
    with pytest.raises(ValueError, match=r"missing \['tests_unseen'\]"):
        leaderboard_json({"tests_seen": seen})


def test_predict_writes_the_leaderboard_file_of_both_test_splits(tmp_path):
    from training_utils import REAL_ALFRED

    from liam_hf import hub
    from liam_hf.config_files import load_config
    from liam_hf.evaluation.config import PredictConfig
    from liam_hf.evaluation.evaluate import predict

    if not (REAL_ALFRED / "json_2.1.0" / "tests_unseen").is_dir():
        pytest.skip("real ALFRED annotations not available")
    torch.manual_seed(0)
    model = LiamForActionPrediction(tiny_liam_config(use_images=False, use_map=False))
    folder = hub.save_model_folder(model, LiamProcessor.from_config(model.config), tmp_path / "model")
    overrides = {
        "model_path": str(folder),
        "data_source": str(REAL_ALFRED),
        "max_episodes": 2,
        "max_steps": 3,
        "output": str(tmp_path / "pred.json"),
        "leaderboard_output": str(tmp_path / "leaderboard.json"),
    }
    pred = predict(load_config(PredictConfig, overrides=overrides))
    board = json.loads((tmp_path / "leaderboard.json").read_text())
    assert set(board) == {"tests_seen", "tests_unseen"} and all(len(board[s]) == 2 for s in board)
    for entry in board["tests_seen"]:
        ((task_id, actions),) = entry.items()
        assert [a["action"] for a in actions] == [a for a in pred[task_id] if a != "<<stop>>"]
        assert all(set(a) == {"action", "object"} for a in actions)


# --- in the synthetic environment (a small generated set, shared by the session) ---------------------------


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    from training_utils import synthetic_root

    return synthetic_root(tmp_path_factory)


def _env_factory():
    from liam_hf.synthetic.env import SyntheticAlfredEnv

    return SyntheticAlfredEnv


def test_expert_succeeds_on_every_generated_validation_trial_and_random_nearly_never(synth):
    from liam_hf.evaluation.rollout import load_trials

    trials = load_trials(str(synth), "valid_seen") + load_trials(str(synth), "valid_unseen")
    assert len(trials) == 8 and {t.split for t in trials} == {"valid_seen", "valid_unseen"}
    expert = success_metrics(
        run_policy(ExpertPolicy(), trials, _env_factory(), num_envs=4, progress_bar=False)
    )
    assert expert["success_rate"] == 1.0 and expert["goal_condition_rate"] == 1.0
    assert expert["plw_success_rate"] == 1.0 and expert["ends"]["stop"] == 8
    random = success_metrics(
        run_policy(RandomPolicy(), trials, _env_factory(), num_envs=8, progress_bar=False)
    )
    assert random["success_rate"] <= 1 / 8 and random["goal_condition_rate"] < 0.5


def test_liam_rollout_cli_end_to_end(synth, tmp_path, capsys):
    from liam_hf import hub
    from liam_hf.commands.cli import main

    torch.manual_seed(0)
    model = LiamForActionPrediction(tiny_liam_config(use_map=False, max_position_embeddings=40))
    folder = hub.save_model_folder(model, LiamProcessor.from_config(model.config), tmp_path / "model")
    out = tmp_path / "rollout"
    argv = ["rollout", "--model_path", str(folder), "--data_source", str(synth), "--max_episodes", "2"]
    argv += ["--ngram_orders", "2", "--num_envs", "2", "--output_dir", str(out), "--no-progress_bar"]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    payload = json.loads((out / "rollouts.json").read_text())
    assert payload["format"] == ROLLOUTS_FORMAT and payload["settings"]["num_envs"] == 2
    results = payload["results"]
    assert set(results) == {"valid_seen", "valid_unseen"}
    assert list(results["valid_unseen"]) == ["liam", "expert", "random", "last_2_actions"]
    for by_policy in results.values():
        for name, entry in by_policy.items():
            assert entry["metrics"]["num_episodes"] == 2 and len(entry["episodes"]) == 2
            assert all(e["policy"] == name and e["end"] in END_REASONS for e in entry["episodes"])
        assert by_policy["expert"]["metrics"]["success_rate"] == 1.0
    assert "| expert | 100.0 | 100.0 | 100.0 | 100.0 |" in printed and "| liam |" in printed
    assert (out / "rollouts.md").read_text() in printed


def test_rollout_refuses_a_pretraining_model_and_an_unknown_split(synth, tmp_path, capsys):
    from liam_hf.modeling.modeling_liam import LiamForContrastivePretraining

    from liam_hf import hub
    from liam_hf.commands.cli import main

    model = LiamForContrastivePretraining(tiny_liam_config())
    folder = hub.save_model_folder(model, LiamProcessor.from_config(model.config), tmp_path / "pre")
    with pytest.raises(SystemExit):
        main(["rollout", "--model_path", str(folder), "--data_source", str(synth), "--max_episodes", "1"])
    assert "is a pre-training model" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["rollout", "--policies", "expert", "--data_source", str(synth), "--splits", "valid_sen"])
    assert "valid_sen" in capsys.readouterr().err
