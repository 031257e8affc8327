"""LiamAgent (DESIGN 1.8): step-by-step decisions on the key/value cache equal the full forward pass."""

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
    batch = processor(
        instructions=[INSTRUCTION],
        frames=[frames],
        actions=[actions],
        maps=[np.stack(maps)],
        return_tensors="pt",
    )
    with torch.no_grad():
        return model(**batch).action_logits[0]


def test_teacher_forced_agent_reproduces_the_full_forward_at_every_step(model, processor):
    frames, maps = episode(len(EPISODE_ACTIONS))
    full = full_forward(model, processor, frames, maps, EPISODE_ACTIONS)
    agent = LiamAgent(model, processor)
    agent.reset(INSTRUCTION)
    for t, (frame, semantic_map) in enumerate(zip(frames, maps)):
        step = agent.act(frame, semantic_map, previous_action=EPISODE_ACTIONS[t - 1] if t else None)
        assert isinstance(step, AgentStep) and step.step == t and step.action_logits.shape == (14,)
        assert (step.action_logits - full[t]).abs().max().item() <= 1e-4
        assert step.action == ACTIONS[int(full[t][:13].argmax())]
        assert 0.0 <= step.progress <= 1.0 and isinstance(step.object, str)
    assert agent._cache.get_seq_length() < 4 * len(frames) + 40  # tokens appended once, never recomputed


def test_agent_feeds_back_its_own_previous_action(model, processor):
    frames, maps = episode(6, seed=1)
    agent = LiamAgent(model, processor)
    agent.reset(INSTRUCTION[0])
    taken, logits = [], []
    for frame, semantic_map in zip(frames, maps):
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
        runs.append(torch.stack([agent.act(f, m).action_logits for f, m in zip(frames, maps)]))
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
