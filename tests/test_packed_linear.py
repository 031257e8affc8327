"""PackedLinears: F.linear on prepacked oneDNN weights equals torch's, and steps aside where it must."""

from __future__ import annotations

import copy
import pickle

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from conftest import tiny_liam_config
from liam_hf.modeling.modeling_liam import LiamForActionPrediction
from liam_hf.processing.processing_liam import LiamProcessor

from liam_hf.agent import LiamAgent
from liam_hf.packed_linear import PACKED_MAX_ROWS, PACKED_MIN_ROWS, PackedLinears, packing_available

pytestmark = pytest.mark.skipif(not packing_available(), reason="torch built without oneDNN")


def _weights(out_features: int = 48, in_features: int = 40) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    return torch.randn(out_features, in_features, generator=g), torch.randn(out_features, generator=g)


@pytest.mark.parametrize("shape", [(PACKED_MIN_ROWS, 40), (17, 40), (PACKED_MAX_ROWS, 40), (1, 5, 40)])
@pytest.mark.parametrize("with_bias", [True, False])
def test_packed_linear_equals_torchs_linear(shape, with_bias):
    weight, bias = _weights()
    x = torch.randn(*shape)
    expected = F.linear(x, weight, bias if with_bias else None)
    mode = PackedLinears()
    with torch.no_grad(), mode:
        got = F.linear(x, weight, bias if with_bias else None)
    assert len(mode) == 1  # the packed kernel ran
    assert got.shape == expected.shape
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-5)


def test_outside_its_range_the_mode_runs_torchs_kernel_bit_for_bit():
    weight, bias = _weights()
    mode = PackedLinears()
    cases = {
        "one row": (torch.randn(1, 40), weight, bias),
        "many rows": (torch.randn(PACKED_MAX_ROWS + 1, 40), weight, bias),
        "bf16": (torch.randn(8, 40).bfloat16(), weight.bfloat16(), bias.bfloat16()),
    }
    for name, (x, w, b) in cases.items():
        with torch.no_grad(), mode:
            got = F.linear(x, w, b)
        assert torch.equal(got, F.linear(x, w, b)), name
    assert len(mode) == 0


def test_a_gradient_to_compute_takes_torchs_kernel():
    weight, bias = _weights()
    weight.requires_grad_(True)
    x = torch.randn(8, 40)
    mode = PackedLinears()
    with mode:
        out = F.linear(x, weight, bias)
    assert out.grad_fn is not None and len(mode) == 0
    out.sum().backward()
    torch.testing.assert_close(weight.grad, torch.ones(48, 8) @ x)


def test_a_weight_changed_in_place_is_packed_again():
    weight, bias = _weights()
    x = torch.randn(8, 40)
    mode = PackedLinears()
    with torch.no_grad(), mode:
        first = F.linear(x, weight, bias)
        weight.mul_(2.0)  # an optimiser step or load_state_dict writes in place
        second = F.linear(x, weight, bias)
    torch.testing.assert_close(first, F.linear(x, weight / 2.0, bias), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(second, F.linear(x, weight, bias), rtol=1e-5, atol=1e-5)


def test_a_patch_convolution_is_the_packed_linear_on_its_patches():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(2, 3, 32, 48, generator=g)
    patchify = torch.nn.Conv2d(3, 24, 8, stride=8, bias=True)
    mode = PackedLinears()
    with torch.no_grad():
        expected = patchify(x)
        with mode:
            got = patchify(x)
    assert len(mode) == 1 and got.shape == expected.shape == (2, 24, 4, 6)
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize(
    "conv",
    [
        torch.nn.Conv2d(3, 8, 3, padding=1),  # kernel != stride
        torch.nn.Conv2d(3, 8, 8, stride=4),  # overlapping patches
        torch.nn.Conv2d(3, 8, 8, stride=8, padding=1),
        torch.nn.Conv2d(4, 8, 8, stride=8, groups=2),
    ],
)
def test_other_convolutions_run_torchs_kernel_bit_for_bit(conv):
    x = torch.randn(1, conv.in_channels, 32, 32)
    mode = PackedLinears()
    with torch.no_grad():
        with mode:
            got = conv(x)
        assert torch.equal(got, conv(x)) and len(mode) == 0


def test_a_weight_made_under_inference_mode_takes_torchs_kernel():
    with torch.inference_mode():
        weight, bias = _weights()  # inference tensors keep no version counter to check a packed copy against
        x = torch.randn(8, 40)
        mode = PackedLinears()
        with mode:
            got = F.linear(x, weight, bias)
        assert torch.equal(got, F.linear(x, weight, bias)) and len(mode) == 0


def test_a_mismatched_call_keeps_torchs_error():
    weight, bias = _weights()
    with torch.no_grad(), PackedLinears(), pytest.raises(RuntimeError, match="shape"):
        F.linear(torch.randn(8, 39), weight, bias)


def test_the_agent_on_the_packed_tower_decides_as_on_the_plain_one():
    torch.manual_seed(0)
    model = LiamForActionPrediction(tiny_liam_config(initializer_range=0.2)).eval()
    processor = LiamProcessor.from_config(model.config)
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, (60, 80, 3), dtype=np.uint8) for _ in range(6)]
    maps = [rng.random((4, 120, 120), dtype=np.float32) for _ in range(6)]
    steps = {}
    for pack in (False, True):
        agent = LiamAgent(model, processor, pack_image_tower=pack)
        agent.reset(["Put a mug on the table.", "Turn left and go to the table."])
        steps[pack] = [agent.act(frame, m) for frame, m in zip(frames, maps, strict=True)]
        assert (agent._packed is not None and len(agent._packed) > 0) == pack
    for plain, packed in zip(steps[False], steps[True], strict=True):
        assert plain.action == packed.action and plain.object == packed.object
        assert (plain.action_logits - packed.action_logits).abs().max().item() <= 1e-4


def test_an_agent_with_packed_weights_can_be_copied_and_pickled():
    torch.manual_seed(0)
    model = LiamForActionPrediction(tiny_liam_config(initializer_range=0.2)).eval()
    processor = LiamProcessor.from_config(model.config)
    frame = np.random.default_rng(0).integers(0, 256, (60, 80, 3), dtype=np.uint8)
    semantic_map = np.zeros((4, 120, 120), dtype=np.float32)
    agent = LiamAgent(model, processor)
    agent.reset(["Put a mug on the table."])
    agent.act(frame, semantic_map)
    assert len(agent._packed) > 0  # oneDNN's opaque tensors: no storage to copy
    twin = copy.deepcopy(agent)
    restored = pickle.loads(pickle.dumps(agent._packed))
    assert len(twin._packed) == 0 and len(restored) == 0 and restored.max_rows == agent._packed.max_rows
    first, second = agent.act(frame, semantic_map), twin.act(frame, semantic_map)
    assert first.action == second.action
    assert (first.action_logits - second.action_logits).abs().max().item() <= 1e-5


class _CountingPackedLinears(PackedLinears):
    """PackedLinears that counts the torch calls its mode intercepts."""

    calls = 0

    def __torch_function__(self, func, types, args=(), kwargs=None):
        self.calls += 1
        return super().__torch_function__(func, types, args, kwargs)


def _three_block_vit_model(**config: object) -> LiamForActionPrediction:
    vision_cfg = {"image_size": 32, "layers": 3, "width": 64, "patch_size": 8}  # 17 tokens a frame
    clip_config = {**tiny_liam_config().clip_model_config, "vision_cfg": vision_cfg}
    torch.manual_seed(0)
    return LiamForActionPrediction(tiny_liam_config(clip_model_config=clip_config, **config)).eval()


def test_image_features_equal_get_image_features_with_the_plain_blocks_outside_the_mode():
    model = _three_block_vit_model()
    pixels = torch.randn(2, 3, 32, 32)
    outside, inside = _CountingPackedLinears(), _CountingPackedLinears()
    with torch.no_grad():
        expected = model.get_image_features(pixels)
        got = outside.image_features(model, pixels)
        with inside:
            in_mode = model.get_image_features(pixels)
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(in_mode, expected, rtol=1e-5, atol=1e-5)
    assert len(outside) == len(inside) > 8  # the two plain blocks' four products each took the packed kernel
    assert outside.calls < inside.calls / 2  # their other calls did not pass through the mode


def test_image_features_checks_the_pixels_and_runs_other_towers_and_dtypes_inside_the_mode():
    model = _three_block_vit_model()
    packed = _CountingPackedLinears()
    with torch.no_grad(), pytest.raises(ValueError, match=r"pixel_values must have shape \(N, 3, 32, 32\)"):
        packed.image_features(model, torch.randn(2, 3, 30, 30))
    resnet = {"image_size": 64, "layers": [1, 1, 1, 1], "width": 16}
    clip_config = {**tiny_liam_config().clip_model_config, "vision_cfg": resnet}
    torch.manual_seed(0)
    other = LiamForActionPrediction(tiny_liam_config(clip_model_config=clip_config)).eval()
    pixels = torch.randn(1, 3, 64, 64)
    with torch.no_grad():
        torch.testing.assert_close(packed.image_features(other, pixels), other.get_image_features(pixels))
    assert packed.calls > 0


def test_plain_vit_block_accepts_only_what_the_packed_block_computes():
    from open_clip.transformer import ResidualAttentionBlock

    from liam_hf.packed_linear import plain_vit_block

    torch.manual_seed(0)
    scaled = ResidualAttentionBlock(64, 4, ls_init_value=0.5).eval()  # LayerScale: called as the block does
    assert plain_vit_block(scaled)
    x = torch.randn(1, 17, 64)
    with torch.no_grad():
        torch.testing.assert_close(PackedLinears()._block(scaled, x), scaled(x), rtol=1e-5, atol=1e-5)
    assert not plain_vit_block(ResidualAttentionBlock(64, 4).train())  # dropout would apply
    assert not plain_vit_block(ResidualAttentionBlock(64, 4, is_cross_attention=True).eval())
    head_scaled = ResidualAttentionBlock(64, 4).eval()
    head_scaled.attn.head_scale = torch.nn.Parameter(torch.ones(4, 1, 1))
    assert not plain_vit_block(head_scaled)


def test_image_features_with_a_gradient_to_compute_are_get_image_features_bit_for_bit():
    model = _three_block_vit_model(freeze_clip=False)  # a tower being trained: open_clip's own blocks
    pixels = torch.randn(2, 3, 32, 32)
    expected = model.get_image_features(pixels)
    got = PackedLinears().image_features(model, pixels)
    assert got.requires_grad and torch.equal(got, expected)
