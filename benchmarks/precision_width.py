"""bf16 autocast against fp32 by model width: where `CPU_BF16_MIN_WIDTH` comes from.

One training step (forward, loss, backward, AdamW; cached CLIP features, no map) of the ViT-B-32-config LIAM
at several hidden sizes, 16 episodes of 46 steps, and of the demo's model (hidden 128, towers 128 / 64) on 8
episodes of 37 steps, each timed in fp32 and under bf16 autocast, interleaved. A ratio above 1 means bf16
is faster. Meaningful on a CPU with native bf16 (AMX or AVX512_BF16); elsewhere bf16 is emulated.

    python -m benchmarks.precision_width [--repeats 5] [--json FILE]
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch

from benchmarks.common import benchmark_main, cpu_description, interleaved
from benchmarks.train_step import episode_batch, full_size_model

HIDDEN_SIZES = (128, 256, 512, 768)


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


def fp32_over_bf16(model: Any, lengths: list[int], repeats: int) -> dict[str, float]:
    """Median step seconds in fp32 and bf16, and their ratio (> 1: bf16 is faster)."""
    batch = episode_batch(model, lengths)
    times = interleaved(
        {"fp32": autocast_step(model, batch, False), "bf16": autocast_step(model, batch, True)}, repeats
    )
    return {"fp32_s": times["fp32"], "bf16_s": times["bf16"], "fp32_over_bf16": times["fp32"] / times["bf16"]}


def measure(repeats: int) -> dict[str, Any]:
    """The fp32 / bf16 step ratio per width, with the width `model_width` gives each model."""
    from liam_hf.modeling.configuration_liam import LiamConfig
    from liam_hf.modeling.modeling_liam import LiamForActionPrediction

    from liam_hf.commands.demo import DEMO_MODEL
    from liam_hf.precision import CPU_BF16_MIN_WIDTH, model_width

    out: dict[str, Any] = {"cpu": cpu_description(), "min_width": CPU_BF16_MIN_WIDTH, "steps": {}}
    for hidden in HIDDEN_SIZES:
        model = full_size_model(use_map=False, hidden_size=hidden, intermediate_size=max(hidden, 256))
        name = f"ViT-B-32 config, hidden {hidden}"
        timing = fp32_over_bf16(model, [46] * 16, repeats)
        out["steps"][name] = {"model_width": model_width(model.config), **timing}
    torch.manual_seed(0)
    demo = LiamForActionPrediction(LiamConfig(**DEMO_MODEL, freeze_clip=True))
    timing = fp32_over_bf16(demo, [37] * 8, repeats)
    out["steps"]["demo model"] = {"model_width": model_width(demo.config), **timing}
    return out


def main(argv: list[str] | None = None) -> int:
    return benchmark_main(__doc__, measure, argv, repeats=5)


if __name__ == "__main__":
    raise SystemExit(main())
