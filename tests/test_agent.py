"""LiamAgent and the model's own step-by-step API (start_episode / step).

Decisions on the key/value cache, single or batched over episodes, equal the full forward pass; the caller's
train / eval mode is left alone.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch
from conftest import tiny_liam_config
from liam_hf.modeling.modeling_liam import LiamForActionPrediction
from liam_hf.processing.processing_liam import ACTIONS, LiamProcessor

from liam_hf.agent import AgentStep, LiamAgent

INSTRUCTION = ["Put a washed apple in the fridge.", "Turn left and walk to the sink.", "Pick up the apple."]
EPISODE_ACTIONS = [
    "RotateLeft_90", "MoveAhead_25", "MoveAhead_25", "LookDown_15", "PickupObject", "RotateRight_90",
    "MoveAhead_25", "OpenObject", "PutObject", "CloseObject", "<<stop>>",
]  # fmt: skip


def make_model(**overrides) -> LiamForActionPrediction:
    torch.manual_seed(0)
    # large random weights: every input matters
    return LiamForActionPrediction(tiny_liam_config(**{"initializer_range": 0.2, **overrides})).eval()


def episode(steps: int, seed: int = 0, channels: int = 4) -> tuple[list[np.ndarray], list[np.ndarray]]:
    rng = np.random.default_rng(seed)
    frames = [rng.integers(0, 256, (60, 80, 3), dtype=np.uint8) for _ in range(steps)]
    maps = [rng.random((channels, 120, 120), dtype=np.float32) for _ in range(steps)]
    return frames, maps


@pytest.fixture(scope="module")
def model() -> LiamForActionPrediction:
    return make_model()


@pytest.fixture(scope="module")
def processor(model) -> LiamProcessor:
    return LiamProcessor.from_config(model.config)


def full_forward(model, processor, frames, maps, actions) -> torch.Tensor:
    return full_forward_of(model, processor, INSTRUCTION, frames, maps, actions)[0]


def test_teacher_forced_agent_reproduces_the_full_forward_at_every_step(model, processor):
    frames, maps = episode(len(EPISODE_ACTIONS))
    full = full_forward(model, processor, frames, maps, EPISODE_ACTIONS)
    agent = LiamAgent(model, processor)
    agent.reset(INSTRUCTION)
    for t, (frame, semantic_map) in enumerate(zip(frames, maps, strict=True)):
        step = agent.act(frame, semantic_map, previous_action=EPISODE_ACTIONS[t - 1] if t else None)
        assert isinstance(step, AgentStep) and step.step == t and step.action_logits.shape == (14,)
        assert (step.action_logits - full[t]).abs().max().item() <= 1e-4
        assert step.action == ACTIONS[int(full[t][:13].argmax())]
        assert 0.0 <= step.progress <= 1.0 and isinstance(step.object, str)
    assert (
        agent.episodes.cache.get_seq_length() < 4 * len(frames) + 40
    )  # tokens appended once, never recomputed


def test_agent_feeds_back_its_own_previous_action(model, processor):
    frames, maps = episode(6, seed=1)
    agent = LiamAgent(model, processor)
    agent.reset(INSTRUCTION[0])
    taken, logits = [], []
    for frame, semantic_map in zip(frames, maps, strict=True):
        step = agent.act(frame, semantic_map)
        taken.append(step.action)
        logits.append(step.action_logits)
    # the full pass with the agent's own actions as history gives the same logits
    batch = processor(
        instructions=[INSTRUCTION[0]],
        frames=[frames],
        actions=[taken],
        maps=[np.stack(maps)],
        return_tensors="pt",
    )
    with torch.no_grad():
        full = model(**batch).action_logits[0]
    torch.testing.assert_close(torch.stack(logits), full, rtol=0, atol=1e-4)


def test_reset_starts_a_fresh_episode(model, processor):
    frames, maps = episode(3, seed=2)
    agent = LiamAgent(model, processor)
    runs = []
    for _ in range(2):
        agent.reset(INSTRUCTION)
        runs.append(torch.stack([agent.act(f, m).action_logits for f, m in zip(frames, maps, strict=True)]))
    torch.testing.assert_close(runs[0], runs[1], rtol=0, atol=0)
    assert agent.step == 3


def test_agent_misuse_is_a_clear_error(model, processor):
    frames, maps = episode(2, seed=3)
    agent = LiamAgent(model, processor)
    with pytest.raises(RuntimeError, match="reset"):
        agent.act(frames[0], maps[0])
    agent.reset(INSTRUCTION)
    with pytest.raises(ValueError, match="step 0"):
        agent.act(frames[0], maps[0], previous_action="MoveAhead")
    with pytest.raises(ValueError, match="semantic map of step 0"):
        agent.act(frames[0], None)
    with pytest.raises(ValueError, match="map channels"):
        agent.act(frames[0], maps[0][:3])
    agent.act(frames[0], maps[0])
    with pytest.raises(ValueError, match="unknown action 'Jump'"):
        agent.act(frames[1], maps[1], previous_action="Jump")


def test_agent_without_pixels_or_maps():
    model = make_model(use_images=False, use_map=False)
    processor = LiamProcessor.from_config(model.config)
    agent = LiamAgent(model, processor)
    agent.reset(INSTRUCTION)
    actions = ["MoveAhead", "RotateLeft", "PickupObject", "<<stop>>"]
    got = [agent.act(previous_action=actions[t - 1] if t else None).action_logits for t in range(4)]
    batch = processor(instructions=[INSTRUCTION], actions=[actions], return_tensors="pt")
    with torch.no_grad():
        full = model(**batch).action_logits[0]
    torch.testing.assert_close(torch.stack(got), full, rtol=0, atol=1e-4)


@pytest.mark.slow
def test_full_size_vit_b_32_runs_a_50_step_episode_on_cpu():
    torch.manual_seed(0)
    model = LiamForActionPrediction.from_open_clip("ViT-B-32").eval()
    processor = LiamProcessor.from_config(model.config)
    agent = LiamAgent(model, processor)
    rng = np.random.default_rng(0)
    agent.reset(INSTRUCTION)
    start = time.time()
    steps = []
    for _ in range(50):
        frame = rng.integers(0, 256, (300, 300, 3), dtype=np.uint8)
        steps.append(agent.act(frame, rng.random((4, 240, 240), dtype=np.float32)))
    elapsed = time.time() - start
    assert len(steps) == 50 and all(torch.isfinite(s.action_logits).all() for s in steps)
    assert elapsed < 300, f"50 steps took {elapsed:.0f} s"


# --- batched stepping (the model's start_episode / step, through the agent) ---------------------------

BATCH_INSTRUCTIONS = [
    INSTRUCTION,
    "Wash the mug.",
    ["Put two pencils on the desk.", "Go to the desk.", "Pick up a pencil.", "Put it down.", "Again."],
]


def full_forward_of(
    model, processor, instruction, frames, maps, actions
) -> tuple[torch.Tensor, torch.Tensor]:
    """Action and object logits of one episode's full forward pass (fp32)."""
    batch = processor(
        instructions=[instruction],
        frames=[frames],
        actions=[actions],
        maps=[np.stack(maps)],
        return_tensors="pt",
    )
    with torch.no_grad():
        out = model(**batch)
    return out.action_logits[0], out.object_logits[0]


def test_batched_agent_equals_each_episodes_full_forward_at_every_step(model, processor):
    steps = 7
    episodes = [episode(steps, seed=10 + i) for i in range(3)]
    agent = LiamAgent(model, processor)
    agent.reset_batch(BATCH_INSTRUCTIONS)
    assert agent.batch_size == 3
    taken = [[] for _ in episodes]
    logits = [[] for _ in episodes]
    for t in range(steps):
        decisions = agent.act_batch([e[0][t] for e in episodes], [e[1][t] for e in episodes])
        for i, d in enumerate(decisions):
            assert d.step == t
            taken[i].append(d.action)
            logits[i].append(d.action_logits)
    for i, (frames, maps) in enumerate(episodes):
        full, _ = full_forward_of(model, processor, BATCH_INSTRUCTIONS[i], frames, maps, taken[i])
        torch.testing.assert_close(torch.stack(logits[i]), full, rtol=0, atol=1e-4)


def test_batched_teacher_forcing_and_keep_drop_finished_episodes(model, processor):
    steps = 6
    episodes = [episode(steps, seed=20 + i) for i in range(3)]
    actions = [EPISODE_ACTIONS[i : i + steps] for i in range(3)]
    agent = LiamAgent(model, processor)
    agent.reset_batch(BATCH_INSTRUCTIONS)
    running = [0, 1, 2]
    got = {i: [] for i in running}
    for t in range(steps):
        if t == 3:  # episode 1 has finished: drop it, the others go on
            agent.keep([0, 2])
            running = [0, 2]
        previous = None if t == 0 else [actions[i][t - 1] for i in running]
        decisions = agent.act_batch(
            [episodes[i][0][t] for i in running], [episodes[i][1][t] for i in running], previous
        )
        for i, d in zip(running, decisions, strict=True):
            got[i].append(d.action_logits)
    assert agent.batch_size == 2 and len(got[1]) == 3
    for i in range(3):
        frames, maps = episodes[i]
        full, _ = full_forward_of(model, processor, BATCH_INSTRUCTIONS[i], frames, maps, actions[i])
        torch.testing.assert_close(torch.stack(got[i]), full[: len(got[i])], rtol=0, atol=1e-4)


def test_model_step_api_is_batched_on_the_cache_and_returns_choices(model, processor):
    """The remote-code API alone (no liam_hf.agent): start_episode / step on processor outputs."""
    frames, maps = episode(4, seed=30)
    text = processor(instructions=[INSTRUCTION, "Wash the mug."], return_tensors="pt")
    episodes = model.start_episode(text["input_ids"], text.get("text_attention_mask"))
    pixels = processor.preprocess_images(frames)
    pooled = processor.preprocess_maps(np.stack(maps))
    chosen = []
    for t in range(4):
        out = model.step(
            episodes, pixel_values=pixels[t].expand(2, -1, -1, -1), maps=pooled[t].expand(2, -1, -1, -1)
        )
        assert out.action_ids.shape == (2,) and out.object_logits.shape == (2, 82)
        torch.testing.assert_close(out.action_ids, out.action_logits[:, :13].argmax(-1), rtol=0, atol=0)
        chosen.append(int(out.action_ids[0]))
    full, objects = full_forward_of(model, processor, INSTRUCTION, frames, maps, [ACTIONS[a] for a in chosen])
    torch.testing.assert_close(out.action_logits[0], full[-1], rtol=0, atol=1e-4)
    torch.testing.assert_close(out.object_logits[0], objects[-1], rtol=0, atol=1e-4)
    assert (
        episodes.num_steps == 4
        and int(episodes.steps_left()[0])
        == model.config.max_position_embeddings - int(episodes.cache.text_length[0]) - 4
    )


def test_model_step_misuse_is_a_clear_error(model, processor):
    frames, maps = episode(1, seed=31)
    text = processor(instructions=[INSTRUCTION], return_tensors="pt")
    episodes = model.start_episode(text["input_ids"], text.get("text_attention_mask"))
    pixels = processor.preprocess_images(frames)
    pooled = processor.preprocess_maps(np.stack(maps))
    with pytest.raises(ValueError, match="step 0"):
        model.step(episodes, pixel_values=pixels, maps=pooled, previous_action_ids=torch.tensor([4]))
    with pytest.raises(ValueError, match="pixel_values of step 0 must have 4 dims with batch 1"):
        model.step(episodes, pixel_values=pixels[0], maps=pooled)
    with pytest.raises(ValueError, match="temperature"):
        model.step(episodes, pixel_values=pixels, maps=pooled, do_sample=True, temperature=0)
    model.step(episodes, pixel_values=pixels, maps=pooled)
    with pytest.raises(ValueError, match=r"real action ids in \[0, 13\)"):
        model.step(episodes, pixel_values=pixels, maps=pooled, previous_action_ids=torch.tensor([13]))
    with pytest.raises(ValueError, match="keep"):
        episodes.keep([1])


def test_steps_beyond_the_position_table_are_refused():
    model = make_model(use_images=False, use_map=False, max_position_embeddings=24)
    processor = LiamProcessor.from_config(model.config)
    agent = LiamAgent(model, processor)
    agent.reset(INSTRUCTION)
    (left,) = agent.steps_left()
    for _ in range(left):
        agent.act()
    assert agent.steps_left() == [0]
    with pytest.raises(ValueError, match="max_position_embeddings=24"):
        agent.act()


def test_sampling_is_seeded_and_a_cold_temperature_is_greedy(model, processor):
    frames, maps = episode(8, seed=40)

    def run(**kwargs) -> list[str]:
        agent = LiamAgent(model, processor, **kwargs)
        agent.reset(INSTRUCTION)
        return [agent.act(f, m).action for f, m in zip(frames, maps, strict=True)]

    greedy = run()
    assert run(do_sample=True, temperature=1e-4, seed=0) == greedy
    hot = run(do_sample=True, temperature=50.0, seed=1)
    assert hot == run(do_sample=True, temperature=50.0, seed=1)
    assert hot != greedy  # at a high temperature the choices are (near) uniform: 8 steps differ somewhere
    with pytest.raises(ValueError, match="temperature"):
        LiamAgent(model, processor, do_sample=True, temperature=-1.0)


# --- the caller's train / eval mode (the agent runs in eval and leaves the mode alone) ------------------


def _modes(module: torch.nn.Module) -> list[bool]:
    return [m.training for m in module.modules()]


def test_building_and_running_the_agent_keeps_the_callers_mode(processor):
    model = make_model().train()
    before = _modes(model)
    agent = LiamAgent(model, processor)
    assert _modes(model) == before  # building it did not switch the model to eval
    frames, maps = episode(2, seed=50)
    agent.reset(INSTRUCTION)
    agent.act(frames[0], maps[0])
    assert model.training and _modes(model) == before


def test_agent_runs_without_dropout_in_a_model_left_in_train_mode(processor):
    model = make_model()
    frames, maps = episode(3, seed=51)
    agent = LiamAgent(model, processor)
    model.train()  # the caller trains on: the agent must still decide in eval mode
    runs = []
    for _ in range(2):
        agent.reset(INSTRUCTION)
        runs.append(torch.stack([agent.act(f, m).action_logits for f, m in zip(frames, maps, strict=True)]))
    torch.testing.assert_close(runs[0], runs[1], rtol=0, atol=0)
    model.eval()
    expected, _ = full_forward_of(
        model, processor, INSTRUCTION, frames, maps, [ACTIONS[int(x)] for x in runs[0][:, :13].argmax(-1)]
    )
    torch.testing.assert_close(runs[0], expected, rtol=0, atol=1e-4)
