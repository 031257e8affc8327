"""bf16 autocast against fp32 by model width: where `CPU_BF16_MIN_WIDTH` comes from.

Training steps (forward, loss, backward, AdamW; cached CLIP features, no map) of the ViT-B-32-config LIAM
at several hidden sizes (16 episodes) and of the demo's model (hidden 128, towers 128 / 64; 8 episodes),
each timed in fp32 and under bf16 autocast, interleaved, two ways: `fixed`, the same batch of 46-step
episodes every step; `varying`, a round of batches that each have another episode length, as
`group_by_length` batches do in training (oneDNN builds and caches a bf16 kernel per shape; fp32 needs
none). A ratio above 1 means bf16 is faster. Meaningful on a CPU with native bf16 (AMX or AVX512_BF16).

    python -m benchmarks.precision_width [--repeats 5] [--json FILE]
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch

from benchmarks.common import benchmark_main, cpu_description, interleaved
from benchmarks.train_step import episode_batch, full_size_model

HIDDEN_SIZES = (128, 256, 512, 768)

#: Episode lengths of the `varying` round: one batch per length (demo model; every third for the others).
VARYING_LENGTHS = tuple(range(10, 100, 2))


def autocast_step(model: Any, batch: dict[str, torch.Tensor], bf16: bool) -> Callable[[], None]:
    """One optimisation step on `batch`, under bf16 autocast or in fp32."""
    optimizer = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-5)
    model.train()

    def step() -> None:
        optimizer.zero_grad(set_to_none=True)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            loss = model(**batch).loss
        loss.backward()
        optimizer.step()

    return step


def fp32_over_bf16(model: Any, episodes: int, lengths: list[int], repeats: int) -> dict[str, float]:
    """Median seconds of a round (one step per length) in fp32 and bf16, and their ratio (> 1: bf16 wins)."""
    batches = [episode_batch(model, [n] * episodes) for n in lengths]

    def round_of(bf16: bool) -> Callable[[], None]:
        steps = [autocast_step(model, b, bf16) for b in batches]
        return lambda: [step() for step in steps]

    times = interleaved({"fp32": round_of(False), "bf16": round_of(True)}, repeats)
    return {"fp32_s": times["fp32"], "bf16_s": times["bf16"], "fp32_over_bf16": times["fp32"] / times["bf16"]}


def both_ways(model: Any, episodes: int, lengths: tuple[int, ...], repeats: int) -> dict[str, Any]:
    """`model_width`, and fp32_over_bf16 on the same batch every step and on a round of lengths."""
    from liam_hf.precision import model_width

    return {
        "model_width": model_width(model.config),
        "fixed": fp32_over_bf16(model, episodes, [46] * 8, repeats),
        "varying": fp32_over_bf16(model, episodes, list(lengths), repeats),
    }


def measure(repeats: int) -> dict[str, Any]:
    """The fp32 / bf16 step ratio per width, with the width `model_width` gives each model."""
    from liam_hf.modeling.configuration_liam import LiamConfig
    from liam_hf.modeling.modeling_liam import LiamForActionPrediction

    from liam_hf.commands.demo import DEMO_MODEL
    from liam_hf.precision import CPU_BF16_MIN_WIDTH

    out: dict[str, Any] = {"cpu": cpu_description(), "min_width": CPU_BF16_MIN_WIDTH, "steps": {}}
    torch.manual_seed(0)
    demo = LiamForActionPrediction(LiamConfig(**DEMO_MODEL, use_map=False, freeze_clip=True))  # as the demo
    out["steps"]["demo model"] = both_ways(demo, 8, VARYING_LENGTHS, repeats)
    for hidden in HIDDEN_SIZES:
        model = full_size_model(use_map=False, hidden_size=hidden, intermediate_size=max(hidden, 256))
        name = f"ViT-B-32 config, hidden {hidden}"
        out["steps"][name] = both_ways(model, 16, VARYING_LENGTHS[::3], repeats)
    return out


def main(argv: list[str] | None = None) -> int:
    return benchmark_main(__doc__, measure, argv, repeats=5)


if __name__ == "__main__":
    raise SystemExit(main())
