"""One end-to-end training step of the full-size model, against the fp32 matmul peak measured beside it.

The step: LIAM with the ViT-B-32 open_clip config (random weights, CLIP frozen), hidden 768, maps on, a batch
of episodes whose lengths are drawn from real ALFRED train episodes, 28 language tokens, forward + loss +
backward + AdamW. Its FLOPs are counted by torch's FlopCounterMode on one step (matmuls and convolutions,
forward and backward). `cache_speedup` times the same step when the frozen CLIP image tower encodes raw
224 px frames inside the step instead of reading cached features.
"""

from __future__ import annotations

import contextlib
import types
from collections.abc import Callable, Iterator
from typing import Any

import torch
import torch.nn.functional as F
from torch.utils.flop_counter import FlopCounterMode

from benchmarks.common import interleaved, matmul_fn

WORDS = 28


#: The model part of scripts/alfred_no_pixels.py's CPU recipe (width 128, no dropout, no frames).
CPU_RECIPE_MODEL = {
    "hidden_size": 128, "intermediate_size": 256, "num_attention_heads": 4, "adapter_hidden_size": 128,
    "attention_dropout": 0.0, "dropout": 0.0, "adapter_dropout": 0.0, "use_images": False,
}  # fmt: skip


def full_size_model(use_map: bool = True, **config: Any) -> Any:
    """The paper-size LIAM (ViT-B-32 config, random weights), CLIP frozen as in end-to-end training.

    `config` overrides LiamConfig fields.
    """
    from liam_hf.modeling.modeling_liam import LiamForActionPrediction

    torch.manual_seed(0)
    return LiamForActionPrediction.from_open_clip("ViT-B-32", use_map=use_map, freeze_clip=True, **config)


def episode_batch(model: Any, lengths: list[int], raw_frames: bool = False) -> dict[str, torch.Tensor]:
    """Padded model inputs for episodes of these lengths (cached features, or raw frames)."""
    config = model.config
    g = torch.Generator().manual_seed(0)
    b, t, d = len(lengths), max(lengths), config.clip_embed_dim
    step_mask = torch.zeros(b, t, dtype=torch.long)
    for i, n in enumerate(lengths):
        step_mask[i, :n] = 1
    labels = torch.randint(0, 13, (b, t), generator=g).masked_fill(step_mask == 0, -100)
    batch = {
        "text_embeds": torch.randn(b, WORDS, d, generator=g),
        "text_attention_mask": torch.ones(b, WORDS, dtype=torch.long),
        "action_ids": labels.clamp(min=0).masked_fill(step_mask == 0, 13),
        "step_mask": step_mask,
        "labels": labels,
        "object_labels": torch.randint(0, 82, (b, t), generator=g).masked_fill(step_mask == 0, -100),
    }
    if raw_frames:
        size = config.clip_model_config["vision_cfg"]["image_size"]
        batch["pixel_values"] = torch.randn(b, t, 3, size, size, generator=g)
    elif config.use_images:
        batch["image_embeds"] = torch.randn(b, t, d, generator=g)
    if config.use_map:
        batch["maps"] = (torch.rand(b, t, config.map_channels, 60, 60, generator=g) > 0.9).float()
    return batch


def step_fn(model: Any, batch: dict[str, torch.Tensor]) -> Callable[[], float]:
    """One optimisation step (forward, loss, backward, AdamW) on `batch`."""
    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=1e-5)
    model.train()

    def step() -> float:
        optimizer.zero_grad(set_to_none=True)
        loss = model(**batch).loss
        loss.backward()
        optimizer.step()
        return float(loss.detach())

    return step


def count_flops(fn: Callable[[], object]) -> tuple[float, dict[str, float]]:
    """(total FLOPs of one call, FLOPs per operator) by FlopCounterMode."""
    counter = FlopCounterMode(display=False)
    with counter:
        fn()
    per_op = {str(k): float(v) for k, v in counter.get_flop_counts().get("Global", {}).items()}
    return float(counter.get_total_flops()), per_op


def plain_map_encoder(encoder: Any, maps: torch.Tensor) -> torch.Tensor:
    """The map encoder as plain NCHW autograd operations (its implementation before this round)."""
    x = F.max_pool2d(F.gelu(encoder.conv2(F.gelu(encoder.conv1(maps)))), 2)
    return F.gelu(encoder.proj(x.flatten(1)))


@contextlib.contextmanager
def plain_encoder(model: Any) -> Iterator[None]:
    """Run `model`'s map encoder as `plain_map_encoder` inside the block (the "before" of a comparison)."""
    encoder = model.map_encoder
    encoder.forward = types.MethodType(plain_map_encoder, encoder)
    try:
        yield
    finally:
        del encoder.forward


def plain_step(model: Any, step: Callable[[], float]) -> Callable[[], float]:
    """`step` with the plain NCHW map encoder."""

    def run() -> float:
        with plain_encoder(model):
            return step()

    return run


def map_encoder_layout(model: Any, lengths: list[int], repeats: int) -> dict[str, float]:
    """The map encoder's forward + backward on the batch's real steps: plain NCHW vs this one.

    This one: channels-last, GELU on the NHWC view, the fused GELU / max-pool backward. With the largest
    difference of outputs and weight gradients between the two.
    """
    batch = episode_batch(model, lengths)
    maps = batch["maps"][batch["step_mask"].bool()]
    encoder = model.map_encoder
    grad = torch.randn(maps.shape[0], model.config.hidden_size, generator=torch.Generator().manual_seed(1))

    def run(fn: Callable[[Any, torch.Tensor], torch.Tensor]) -> list[torch.Tensor]:
        encoder.zero_grad(set_to_none=True)
        out = fn(encoder, maps)
        out.backward(grad)
        return [out.detach()] + [p.grad for p in encoder.parameters()]

    def module(enc: Any, x: torch.Tensor) -> torch.Tensor:
        return enc(x)

    plain, fast = run(plain_map_encoder), run(module)
    t = interleaved({"plain": lambda: run(plain_map_encoder), "fast": lambda: run(module)}, repeats)
    return {
        "map_encoder_plain_nchw_s": t["plain"],
        "map_encoder_s": t["fast"],
        "map_encoder_layout_speedup": t["plain"] / t["fast"],
        "map_encoder_max_abs_diff_output": float((plain[0] - fast[0]).abs().max()),
        "map_encoder_max_rel_diff_weight_grad": max(float((a - b).abs().max() / a.abs().max())
                                                    for a, b in zip(plain[1:], fast[1:], strict=True)),
    }  # fmt: skip


def cpu_recipe_steps(lengths: list[int], repeats: int) -> dict[str, Any]:
    """The CPU-recipe step of scripts/alfred_no_pixels.py (width 128, no frames): plain vs this map encoder.

    With the 4-channel map and the 4 + 16 object-channel map, and without the map, all interleaved.
    """
    result: dict[str, Any] = {"episode_lengths": lengths}
    no_map = full_size_model(use_map=False, **CPU_RECIPE_MODEL)
    fns = {"no_map": step_fn(no_map, episode_batch(no_map, lengths))}
    for channels in (4, 20):
        model = full_size_model(map_channels=channels, **CPU_RECIPE_MODEL)
        step = step_fn(model, episode_batch(model, lengths))
        fns[f"map{channels}"], fns[f"map{channels}_plain"] = step, plain_step(model, step)
    t = interleaved(fns, repeats)
    for channels in (4, 20):
        result[f"map{channels}_plain_nchw_step_s"] = t[f"map{channels}_plain"]
        result[f"map{channels}_step_s"] = t[f"map{channels}"]
        result[f"map{channels}_speedup"] = t[f"map{channels}_plain"] / t[f"map{channels}"]
    result["no_map_step_s"] = t["no_map"]
    return result


def map_encoder_padding(model: Any, lengths: list[int], repeats: int) -> dict[str, float]:
    """The map encoder's forward + backward on every padded step (before) vs the real steps only (now)."""
    batch = episode_batch(model, lengths)
    maps, valid = batch["maps"], batch["step_mask"].bool()

    def run(x: torch.Tensor) -> None:
        model.map_encoder(x).sum().backward()

    t = interleaved({"padded": lambda: run(maps.flatten(0, 1)), "real": lambda: run(maps[valid])}, repeats)
    return {
        "map_encoder_padded_s": t["padded"],
        "map_encoder_real_only_s": t["real"],
        "map_encoder_speedup": t["padded"] / t["real"],
        "padded_steps": int(valid.numel()),
        "real_steps": int(valid.sum()),
    }


def measure(
    lengths: list[int], repeats: int, raw_lengths: list[int], raw_repeats: int, cpu_recipe: bool = True
) -> dict[str, Any]:
    """flop_efficiency of the cached step and cache_speedup (raw frames vs cached, same episodes).

    Also the map encoder's before / after figures and (`cpu_recipe`) those of the CPU-recipe step on the
    same episodes.
    """
    model = full_size_model()
    cached = step_fn(model, episode_batch(model, lengths))
    flops, per_op = count_flops(cached)
    peak, peak_flops = matmul_fn()
    peak_reps = 5
    times = interleaved({"step": cached, "plain": plain_step(model, cached),
                         "peak": lambda: [peak() for _ in range(peak_reps)]}, repeats)  # fmt: skip
    peak_gflops = peak_flops * peak_reps / times["peak"] / 1e9
    achieved = flops / times["step"] / 1e9
    conv = sum(v for k, v in per_op.items() if "convolution" in k)
    padding = map_encoder_padding(model, lengths, repeats)
    layout = map_encoder_layout(model, lengths, repeats)
    raw_model = full_size_model()
    raw = step_fn(raw_model, episode_batch(raw_model, raw_lengths, raw_frames=True))
    small = step_fn(model, episode_batch(model, raw_lengths))
    pair = interleaved({"raw": raw, "cached": small}, raw_repeats)
    return {
        "flop_efficiency": achieved / peak_gflops,
        "cache_speedup": pair["raw"] / pair["cached"],
        "episodes": len(lengths),
        "episode_lengths": lengths,
        "gflop_per_step": flops / 1e9,
        "conv_gflop_per_step": conv / 1e9,
        "flops_by_op_gflop": {k: round(v / 1e9, 2) for k, v in sorted(per_op.items())},
        "step_seconds": times["step"],
        "step_seconds_plain_nchw_map_encoder": times["plain"],
        "flop_efficiency_plain_nchw_map_encoder": flops / times["plain"] / 1e9 / peak_gflops,
        "achieved_gflops": achieved,
        "fp32_peak_gflops": peak_gflops,
        "cache_speedup_episode_lengths": raw_lengths,
        "raw_frames_step_seconds": pair["raw"],
        "cached_step_seconds_same_episodes": pair["cached"],
        **padding,
        **layout,
        **({"cpu_recipe": cpu_recipe_steps(lengths, repeats)} if cpu_recipe else {}),
    }


#: Operators whose FLOPs FlopCounterMode counts; the profile sums the rest as "other".
COUNTED_OPS = {"aten::mm": "matmul", "aten::addmm": "matmul", "aten::bmm": "matmul",
               "aten::mkldnn_convolution": "conv", "aten::convolution_backward": "conv"}  # fmt: skip


def self_seconds(step: Callable[[], float]) -> dict[str, float]:
    """Self CPU seconds per operator of one call of `step` under torch.profiler (after one warm-up call)."""
    from torch.profiler import ProfilerActivity, profile

    step()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        step()
    return {e.key: e.self_cpu_time_total / 1e6 for e in prof.key_averages()}


def kind_totals(times: dict[str, float]) -> dict[str, float]:
    """Seconds of all operators, of the matmuls, of the convolutions and of the rest."""
    kinds = {
        kind: sum(v for k, v in times.items() if COUNTED_OPS.get(k) == kind) for kind in ("matmul", "conv")
    }
    total = sum(times.values())
    return {"all": total, **kinds, "other": total - sum(kinds.values())}


KIND_LABELS = {"all": "all operators", "matmul": "matmul (mm, addmm, bmm)", "conv": "convolution (fwd, bwd)",
               "other": "other: elementwise, dropout RNG, copies, softmax, pool, AdamW"}  # fmt: skip


def profile_markdown(lengths: list[int], rows: int = 14) -> str:
    """The full-size step's profile with the plain NCHW map encoder and with this one, as a Markdown table."""
    model = full_size_model()
    step = step_fn(model, episode_batch(model, lengths))
    before, after = self_seconds(plain_step(model, step)), self_seconds(step)
    lines = ["| operator | plain NCHW encoder, s | this encoder, s |", "|---|---:|---:|"]
    for name in sorted(before, key=lambda k: -max(before[k], after.get(k, 0.0)))[:rows]:
        lines.append(f"| `{name}` | {before[name]:.2f} | {after.get(name, 0.0):.2f} |")
    kb, ka = kind_totals(before), kind_totals(after)
    for kind, label in KIND_LABELS.items():
        lines.append(f"| **{label}** | {kb[kind]:.2f} ({kb[kind] / kb['all']:.0%}) | {ka[kind]:.2f} "
                     f"({ka[kind] / ka['all']:.0%}) |")  # fmt: skip
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    """`python -m benchmarks.train_step --cpu-recipe | --profile`: one part of the train_step section."""
    import argparse
    import json

    from benchmarks.common import alfred_train_lengths, cpu_description, sample_lengths

    parser = argparse.ArgumentParser(description=main.__doc__)
    parser.add_argument("--cpu-recipe", action="store_true", help="the width-128 step, plain vs this encoder")
    parser.add_argument("--profile", action="store_true", help="torch.profiler table of the full-size step")
    parser.add_argument("--episodes", type=int, default=16, help="episodes (ALFRED lengths, seed 0)")
    args = parser.parse_args(argv)
    lengths = sample_lengths(alfred_train_lengths(), args.episodes)
    print(json.dumps(cpu_description()))
    if args.cpu_recipe:
        print(json.dumps(cpu_recipe_steps(lengths, 3), indent=2))
    if args.profile:
        print(profile_markdown(lengths))
    print(json.dumps({"load_average_1min_after": cpu_description()["load_average_1min"]}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
