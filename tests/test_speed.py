"""Speed-motivated behaviour that must hold (outputs equal, less work)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from liam_hf.modeling.modeling_liam import MAP_CHUNK, LiamForActionPrediction

from tests.conftest import tiny_liam_config


def test_map_encoder_runs_only_on_real_steps() -> None:
    torch.manual_seed(0)
    model = LiamForActionPrediction(tiny_liam_config(use_map=True)).eval()
    seen: list[int] = []
    model.map_encoder.register_forward_hook(lambda module, args, out: seen.append(args[0].shape[0]))
    step_mask = torch.tensor([[1, 1, 1, 1, 1], [1, 1, 0, 0, 0]])
    batch = {
        "text_embeds": torch.randn(2, 3, model.config.clip_embed_dim),
        "text_attention_mask": torch.ones(2, 3, dtype=torch.long),
        "image_embeds": torch.randn(2, 5, model.config.clip_embed_dim),
        "action_ids": torch.randint(0, 12, (2, 5)),
        "maps": torch.rand(2, 5, 4, 60, 60),
        "step_mask": step_mask,
    }
    with torch.no_grad():
        padded = model(**batch).action_logits
        text = ("text_embeds", "text_attention_mask")
        short = model(**{k: v[1:] if k in text else v[1:, :2] for k, v in batch.items()})
    assert seen[0] == int(step_mask.sum()) == 7
    torch.testing.assert_close(padded[1, :2], short.action_logits[0], rtol=0, atol=1e-5)


def test_map_encoder_equals_the_plain_nchw_computation() -> None:
    """The fast map encoder gives the outputs and weight gradients of the plain NCHW autograd composition.

    Fast: channels-last, with its fused GELU / max-pool backward. Ties in the pool included (sparse binary
    maps make many equal values in a window).
    """
    torch.manual_seed(0)
    encoder = LiamForActionPrediction(tiny_liam_config(use_map=True, map_channels=6)).map_encoder
    maps = (torch.rand(MAP_CHUNK + 3, 6, 60, 60) > 0.9).float()  # two chunks
    grad = torch.randn(len(maps), encoder.proj.out_features)

    def outputs(fast: bool) -> list[torch.Tensor]:
        encoder.zero_grad(set_to_none=True)
        if fast:
            out = encoder(maps)
        else:
            x = F.max_pool2d(F.gelu(encoder.conv2(F.gelu(encoder.conv1(maps)))), 2)
            out = F.gelu(encoder.proj(x.flatten(1)))
        out.backward(grad)
        return [out.detach()] + [p.grad for p in encoder.parameters()]

    reference = outputs(False)
    for plain, fast in zip(reference, outputs(True), strict=True):
        torch.testing.assert_close(fast, plain, rtol=1e-5, atol=1e-5 * float(plain.abs().max()))
    with torch.no_grad():  # inference takes the plain pool (no indices kept)
        torch.testing.assert_close(encoder(maps), reference[0], rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(encoder(maps[:1]), reference[0][:1], rtol=1e-5, atol=1e-6)
