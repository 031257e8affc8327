"""Hugging Face conventions a user relies on (issue 15).

A single episode's frames, dtype, decoding batches of ids, output_attentions / output_hidden_states and
attn_implementation.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import tiny_liam_config
from liam_hf.modeling.modeling_liam import LiamForActionPrediction, LiamForContrastivePretraining
from liam_hf.processing.processing_liam import LiamProcessor
from PIL import Image

from liam_hf.agent import LiamAgent

ACTIONS = ["MoveAhead", "PickupObject", "<<stop>>"]


def _frames(n: int = 3) -> list[np.ndarray]:
    g = np.random.default_rng(0)
    return [(g.random((40, 40, 3)) * 255).astype(np.uint8) for _ in range(n)]


@pytest.fixture(scope="module")
def model() -> LiamForActionPrediction:
    torch.manual_seed(0)
    return LiamForActionPrediction(tiny_liam_config(use_map=False)).eval()


@pytest.fixture(scope="module")
def processor(model) -> LiamProcessor:
    return LiamProcessor.from_config(model.config)


def _batch(processor: LiamProcessor) -> dict[str, torch.Tensor]:
    return processor(instructions=["pick up the apple"], frames=[_frames()], actions=[ACTIONS])


def test_a_single_image_as_frames_is_a_clear_error(processor):
    image = Image.fromarray(_frames(1)[0])
    with pytest.raises(
        TypeError, match=r"frames\[0\] must be the list of frames of episode 0.*frames=\[\[frame_0"
    ):
        processor(frames=[image])
    with pytest.raises(TypeError, match=r"frames\[0\] must be the list of frames"):
        processor(instructions=["go"], frames=[_frames(1)[0]], actions=[["<<stop>>"]])
    assert processor(frames=[[image]])["pixel_values"].shape == (1, 1, 3, 32, 32)


@pytest.mark.parametrize("how", ["to", "dtype"])
def test_a_bfloat16_model_takes_float32_inputs(model, processor, tmp_path, how):
    if how == "to":
        low = LiamForActionPrediction(model.config).eval()
        low.load_state_dict(model.state_dict())
        low = low.to(torch.bfloat16)
    else:
        model.save_pretrained(tmp_path)
        low = LiamForActionPrediction.from_pretrained(tmp_path, dtype=torch.bfloat16).eval()
    assert low.dtype == torch.bfloat16
    batch = _batch(processor)
    assert batch["pixel_values"].dtype == torch.float32
    with torch.no_grad():
        out = low(**batch)
        ref = model(**batch)
    assert out.action_logits.dtype == torch.bfloat16
    torch.testing.assert_close(out.action_logits.float(), ref.action_logits, atol=0.1, rtol=0.1)
    agent = LiamAgent(low, processor)
    agent.reset("pick up the apple")
    assert agent.act(_frames(1)[0]).action in model.config.action_names


def test_a_bfloat16_contrastive_model_takes_float32_pixels(processor):
    model = LiamForContrastivePretraining(tiny_liam_config(use_map=False)).to(torch.bfloat16)
    batch = _batch(processor)
    with torch.no_grad():
        out = model(pixel_values=batch["pixel_values"], action_ids=batch["action_ids"])
    assert torch.isfinite(out.loss.float())


def test_decode_actions_takes_ids_of_any_shape(processor):
    ids = torch.tensor([[4, 5, 12], [0, 12, 13]])
    assert processor.decode_actions(ids) == [
        ["MoveAhead_25", "PickupObject", "<<stop>>"],
        ["LookDown_15", "<<stop>>", "<<pad>>"],
    ]
    assert processor.decode_actions(ids[0]) == ["MoveAhead_25", "PickupObject", "<<stop>>"]
    assert processor.decode_actions(torch.tensor(12)) == "<<stop>>"
    assert processor.decode_objects(np.array([[0, 2]])) == [["NoObject", "Apple"]]
    with pytest.raises(TypeError, match="argmax"):
        processor.decode_actions(torch.zeros(2, 3, 14))
    with pytest.raises(ValueError, match="outside the vocabulary"):
        processor.decode_actions([14])


def test_output_attentions_and_hidden_states_are_returned(model, processor):
    batch = _batch(processor)
    with torch.no_grad():
        plain = model(**batch)
        out = model(**batch, output_attentions=True, output_hidden_states=True)
    assert plain.attentions is None and plain.hidden_states is None
    torch.testing.assert_close(out.action_logits, plain.action_logits, atol=1e-5, rtol=1e-5)
    layers = model.config.num_hidden_layers
    assert len(out.hidden_states) == layers + 1 and len(out.attentions) == layers
    tokens = out.hidden_states[0].shape[1]
    assert out.attentions[0].shape == (1, model.config.num_attention_heads, tokens, tokens)
    torch.testing.assert_close(out.attentions[0].sum(-1), torch.ones(out.attentions[0].shape[:-1]))
    # the attention rule holds in the weights: language (the first tokens) never attends to a frame
    words = int(batch["text_attention_mask"].sum())
    assert float(out.attentions[0][0, :, :words, words:].abs().max()) == 0.0


def test_attn_implementation_eager_is_honoured(model, processor, tmp_path, monkeypatch):
    model.save_pretrained(tmp_path)
    eager = LiamForActionPrediction.from_pretrained(tmp_path, attn_implementation="eager").eval()
    assert eager.config._attn_implementation == "eager"
    batch = _batch(processor)
    calls = []
    sdpa = torch.nn.functional.scaled_dot_product_attention
    monkeypatch.setattr(
        torch.nn.functional, "scaled_dot_product_attention", lambda *a, **k: calls.append(1) or sdpa(*a, **k)
    )
    with torch.no_grad():
        out = eager(**batch)
        eager_calls = len(calls)
        ref = model(**batch)
    # the fusion layers skip SDPA (the CLIP towers are open_clip's own)
    assert len(calls) - 2 * eager_calls == model.config.num_hidden_layers
    torch.testing.assert_close(out.action_logits, ref.action_logits, atol=1e-5, rtol=1e-5)


def test_output_flags_a_model_cannot_honour_are_refused(processor):
    model = LiamForContrastivePretraining(tiny_liam_config(use_map=False))
    batch = _batch(processor)
    with pytest.raises(ValueError, match="no attentions or hidden states"):
        model(pixel_values=batch["pixel_values"], action_ids=batch["action_ids"], output_attentions=True)
