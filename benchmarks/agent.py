"""The agent's decision on the key/value cache, against reading its weights, recomputing, and the CLIP peak.

* `weight_read_ratio`: one cached step of the fusion part (frame feature given; map encoder, embeddings,
  layers and heads) over the time to copy as many bytes as the fusion part's weights, same run. A step that
  reads every weight once cannot be faster than that copy.
* `speedup_<n>`: recomputing the whole episode (what E.T. does at every step) over the cached step, with n
  steps already taken (20 language tokens).
* `e2e_peak_fraction`: the whole decision as `LiamAgent.act` runs it (a raw 300 x 300 frame and a map in,
  action out: preprocessing, the CLIP image tower at batch 1, the fusion step) against the image tower's
  FLOP count over the fp32 matmul peak measured in the same run (1.0 = the decision costs no more than the
  tower at peak). The FLOPs are those `get_image_features` executes: since 62cd601 its last block runs from
  the class token only (8.15 GFLOP instead of the full tower's 8.73 for ViT-B-32). The agent's default
  encodes the frame on prepacked oneDNN weights (`liam_hf.packed_linear`); `e2e_peak_fraction_plain_tower`
  is the same decision with `pack_image_tower=False`, interleaved in the same loop.
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
import torch

from benchmarks.common import interleaved, matmul_fn
from benchmarks.train_step import count_flops, full_size_model

WORDS = 20


def _clone(cache: Any) -> Any:
    """A cache that can be stepped without changing `cache` (its tensors are never written in place)."""
    out = copy.copy(cache)
    out.key_cache = list(cache.key_cache)
    out.value_cache = list(cache.value_cache)
    return out


def fusion_bytes(model: Any) -> int:
    """Bytes of every weight outside the CLIP towers (what one cached step reads)."""
    return sum(p.numel() * p.element_size() for n, p in model.named_parameters() if not n.startswith("clip."))


def _episode(model: Any, steps: int) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(steps)
    d, c = model.config.clip_embed_dim, model.config.map_channels
    return {
        "text": torch.randn(1, WORDS, d, generator=g),
        "frames": torch.randn(1, steps + 1, d, generator=g),
        "maps": (torch.rand(1, steps + 1, c, 60, 60, generator=g) > 0.9).float(),
        "actions": torch.randint(0, 12, (1, steps + 1), generator=g),
    }


def step_pair(model: Any, steps: int) -> tuple[Any, Any, float]:
    """(cached step, full recompute, max |logit difference|) for a decision after `steps` steps."""
    e = _episode(model, steps)
    mask = torch.ones(1, WORDS, dtype=torch.long)
    with torch.no_grad():
        prefix = model(
            text_embeds=e["text"],
            text_attention_mask=mask,
            image_embeds=e["frames"][:, :steps],
            maps=e["maps"][:, :steps],
            action_ids=e["actions"][:, :steps],
            use_cache=True,
        ).past_key_values

    @torch.no_grad()
    def cached() -> torch.Tensor:
        return model(
            image_embeds=e["frames"][:, steps:],
            maps=e["maps"][:, steps:],
            previous_action_ids=e["actions"][:, steps - 1 : steps],
            past_key_values=_clone(prefix),
        ).action_logits[0, -1]

    @torch.no_grad()
    def recompute() -> torch.Tensor:
        return model(
            text_embeds=e["text"],
            text_attention_mask=mask,
            image_embeds=e["frames"],
            maps=e["maps"],
            action_ids=e["actions"],
        ).action_logits[0, -1]

    return cached, recompute, float((cached() - recompute()).abs().max())


def _agent_decision(model: Any, steps: int, pack_image_tower: bool = True) -> tuple[Any, float]:
    """(the next LiamAgent.act on a raw frame after `steps` decisions, the image tower's FLOPs at batch 1)."""
    from liam_hf.processing.processing_liam import LiamProcessor
    from PIL import Image

    from liam_hf.agent import LiamAgent

    processor = LiamProcessor.from_config(model.config)
    agent = LiamAgent(model, processor, pack_image_tower=pack_image_tower)
    agent.reset("put a washed apple on the counter")
    rng = np.random.default_rng(0)
    frames = [Image.fromarray(rng.integers(0, 256, (300, 300, 3), dtype=np.uint8)) for _ in range(4)]
    semantic_map = (rng.random((model.config.map_channels, 60, 60)) > 0.9).astype(np.float32)
    for i in range(steps):
        agent.act(frames[i % 4], semantic_map=semantic_map)
    counter = [steps]

    def decide() -> object:  # the next decision of the episode (the cache grows by 3 tokens per call)
        counter[0] += 1
        return agent.act(frames[counter[0] % 4], semantic_map=semantic_map)

    size = model.config.clip_model_config["vision_cfg"]["image_size"]
    pixels = torch.randn(1, 3, size, size)
    with torch.no_grad():
        tower_flops, _ = count_flops(lambda: model.get_image_features(pixels))
    return decide, tower_flops


def measure(lengths: tuple[int, ...], repeats: int, agent_steps: int) -> dict[str, Any]:
    """The three agent figures and their context (fp32, the process's threads)."""
    model = full_size_model().eval()
    n_bytes = fusion_bytes(model)
    source = torch.empty(n_bytes // 4, dtype=torch.float32).normal_()
    dest = torch.empty_like(source)
    out: dict[str, Any] = {"fusion_weight_bytes": n_bytes, "speedup": {}, "max_abs_logit_diff": {}}
    for steps in lengths:
        cached, recompute, diff = step_pair(model, steps)
        fns = {"cached": cached, "recompute": recompute}
        if steps == 100:
            fns["copy"] = lambda: dest.copy_(source)
        t = interleaved(fns, repeats)
        out["speedup"][str(steps)] = t["recompute"] / t["cached"]
        out["max_abs_logit_diff"][str(steps)] = diff
        if steps == 100:
            out.update(cached_step_ms=1e3 * t["cached"], weight_copy_ms=1e3 * t["copy"])
            out["weight_read_ratio"] = t["cached"] / t["copy"]
    decide, tower_flops = _agent_decision(model, agent_steps)
    decide_plain, _ = _agent_decision(model, agent_steps, pack_image_tower=False)
    peak, peak_flops = matmul_fn()
    t = interleaved({"decision": decide, "decision_plain_tower": decide_plain, "peak": peak}, repeats)
    peak_gflops = peak_flops / t["peak"] / 1e9
    ideal = tower_flops / (peak_gflops * 1e9)
    out.update(
        e2e_decision_ms=1e3 * t["decision"],
        e2e_decision_plain_tower_ms=1e3 * t["decision_plain_tower"],
        e2e_after_steps=agent_steps,
        image_tower_gflop=tower_flops / 1e9,
        tower_at_peak_ms=1e3 * ideal,
        fp32_peak_gflops=peak_gflops,
        e2e_peak_fraction=ideal / t["decision"],
        e2e_peak_fraction_plain_tower=ideal / t["decision_plain_tower"],
    )
    return out
