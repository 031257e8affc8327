"""The image tower's blocks with one q/k/v product (`self_attention_block`) against three, in one run.

open_clip 4.x's `ResidualAttentionBlock` hands its own input to `Attention` as keys and values, which then
projects queries, keys and values with three products of a third of `in_proj_weight` each;
`get_image_features` without a gradient runs every block before the class-token block through
`self_attention_block`, one product of the whole weight. Interleaved in one process, `get_image_features`
as it is (`fused`) and with each such block called as open_clip calls it (`three_products`, the code
before), on the ViT-B-32 config (random weights, fp32): a frame at batch 1, plain and inside
`PackedLinears`, and the feature cache's batch of 32. Medians in ms, speedups, and the largest feature
difference. (`LiamAgent` runs such blocks through `PackedLinears.image_features`, one product too:
`benchmarks.packed_linear`.)

    python -m benchmarks.fused_qkv [--repeats 9] [--json FILE]
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch

from benchmarks.common import benchmark_main, cpu_description, interleaved


def _variants(fn: Callable[[], Any]) -> dict[str, Callable[[], Any]]:
    """`fn` with the fused blocks (as the code is) and with each block called as open_clip calls it."""
    from liam_hf.modeling import modeling_liam

    fused = modeling_liam.self_attention_block

    def three_products() -> Any:
        modeling_liam.self_attention_block = lambda block, x: block(x)
        try:
            return fn()
        finally:
            modeling_liam.self_attention_block = fused

    return {"three_products": three_products, "fused": fn}


def _compare(fn: Callable[[], Any], repeats: int) -> dict[str, float]:
    variants = _variants(fn)
    t = interleaved(variants, repeats)
    out = {f"{name}_ms": 1e3 * s for name, s in t.items()}
    out["speedup"] = t["three_products"] / t["fused"]
    out["max_abs_diff"] = float((variants["three_products"]() - variants["fused"]()).abs().max())
    return out


def measure(repeats: int) -> dict[str, Any]:
    """The three comparisons, fp32, the process's threads."""
    from benchmarks.train_step import full_size_model
    from liam_hf.packed_linear import PackedLinears

    torch.manual_seed(0)
    model = full_size_model().eval()
    size = model.config.image_size
    one, batch = torch.randn(1, 3, size, size), torch.randn(32, 3, size, size)
    packed = PackedLinears()

    def packed_one() -> torch.Tensor:
        with packed:
            return model.get_image_features(one)

    with torch.no_grad():
        out: dict[str, Any] = {
            "batch_1": _compare(lambda: model.get_image_features(one), repeats),
            "batch_1_packed": _compare(packed_one, repeats),
            "batch_32": _compare(lambda: model.get_image_features(batch), repeats),
        }
    return {**out, "cpu": cpu_description()}


def main(argv: list[str] | None = None) -> int:
    return benchmark_main(__doc__, measure, argv, repeats=9)


if __name__ == "__main__":
    raise SystemExit(main())
