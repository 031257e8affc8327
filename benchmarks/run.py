"""Agent step on the key/value cache vs recomputing the episode (DESIGN 1.8), measured in one run.

Full-size LIAM (ViT-B-32 config, hidden 768, 2 layers, 8 heads, with maps), random weights, CPU.
Language and frame features are precomputed (the CLIP towers cost the same one new frame in both ways);
what is timed is one decision at step T of an episode whose cache holds about 200 tokens:

* cached: append frame T, map T and the action token of a_{T-1}; run each layer for those 3 tokens only;
* recompute: the full forward pass over the whole episode so far (what E.T. and the authors do).

Usage: python benchmarks/run.py [--words 20] [--steps 60] [--repeats 30] [--bf16] [--threads N]
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import platform
import statistics
import time

import torch
from liam_hf.modeling.modeling_liam import LiamCache, LiamForActionPrediction


def _clone(cache: LiamCache) -> LiamCache:
    """A cache that can be stepped without changing `cache` (its tensors are never written in place)."""
    out = copy.copy(cache)
    out.key_cache = list(cache.key_cache)
    out.value_cache = list(cache.value_cache)
    return out


def _time(fn, repeats: int) -> list[float]:
    for _ in range(3):
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append((time.perf_counter() - start) * 1000.0)
    return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--words", type=int, default=20, help="language tokens (one per word)")
    parser.add_argument("--steps", type=int, default=60, help="steps already in the cache")
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--bf16", action="store_true", help="bf16 autocast (AMX on this CPU)")
    parser.add_argument("--no-map", action="store_true", help="use_map=False (no map encoder in the step)")
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--json", action="store_true", help="print the result as JSON only")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)

    torch.manual_seed(0)
    model = LiamForActionPrediction.from_open_clip("ViT-B-32", use_map=not args.no_map).eval()
    config = model.config
    d, steps = config.clip_embed_dim, args.steps
    text = torch.randn(1, args.words, d)
    text_mask = torch.ones(1, args.words, dtype=torch.long)
    frames = torch.randn(1, steps + 1, d)
    maps = torch.rand(1, steps + 1, config.map_channels, 60, 60) if config.use_map else None

    def maps_of(part: slice) -> dict:
        return {"maps": maps[:, part]} if maps is not None else {}

    actions = torch.randint(0, 12, (1, steps + 1))
    autocast = torch.autocast("cpu", dtype=torch.bfloat16, enabled=args.bf16)

    with torch.no_grad(), autocast:
        prefix = model(
            text_embeds=text,
            text_attention_mask=text_mask,
            image_embeds=frames[:, :steps],
            **maps_of(slice(0, steps)),
            action_ids=actions[:, :steps],
            use_cache=True,
        ).past_key_values
        cached_tokens = prefix.get_seq_length()

        def cached_step() -> torch.Tensor:
            return model(
                image_embeds=frames[:, steps:],
                **maps_of(slice(steps, None)),
                previous_action_ids=actions[:, steps - 1 : steps],
                past_key_values=_clone(prefix),
            ).action_logits[0, -1]

        def recompute() -> torch.Tensor:
            return model(
                text_embeds=text,
                text_attention_mask=text_mask,
                image_embeds=frames,
                **maps_of(slice(None)),
                action_ids=actions,
            ).action_logits[0, -1]

        max_diff = (cached_step().float() - recompute().float()).abs().max().item()
        # interleave the two so that machine load affects both alike
        cached_ms, full_ms = [], []
        for _ in range(3):
            cached_ms += _time(cached_step, args.repeats // 3 or 1)
            full_ms += _time(recompute, args.repeats // 3 or 1)

    cached, full = statistics.median(cached_ms), statistics.median(full_ms)
    new_tokens = 3 if config.use_map else 2
    result = {
        "model": "LIAM ViT-B-32 config, hidden 768, 2 layers, 8 heads, "
        + ("maps on" if config.use_map else "no maps")
        + " (random weights)",
        "precision": "bf16 autocast" if args.bf16 else "fp32",
        "threads": torch.get_num_threads(),
        "cpu": platform.processor() or platform.machine(),
        "torch": torch.__version__,
        "cached_tokens_before_step": cached_tokens,
        "episode_tokens_recomputed": cached_tokens + new_tokens,
        "cached_step_ms_median": round(cached, 2),
        "recompute_ms_median": round(full, 2),
        "speedup_recompute_over_cached": round(full / cached, 2),
        "max_abs_logit_diff": max_diff,
        "repeats_each": len(cached_ms),
        "load_average_1min": round(os.getloadavg()[0], 2),
    }
    if args.json:
        print(json.dumps(result, indent=2))
        return
    print(json.dumps(result, indent=2))
    print()
    print("| way | tokens run through the layers | ms per step (median) |")
    print("|---|---|---|")
    print(f"| KV cache (LiamAgent) | {new_tokens} new, against {cached_tokens} cached | {cached:.2f} |")
    print(f"| recompute the episode | {cached_tokens + new_tokens} | {full:.2f} |")
    print(f"| ratio recompute / cached | | {full / cached:.1f}x |")


if __name__ == "__main__":
    main()
