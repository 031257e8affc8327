"""The image tower's linears on prepacked oneDNN weights (`liam_hf.packed_linear`) against torch's kernel.

For the ViT-B-32 tower's weight shapes, GFLOP/s of `torch.nn.functional.linear` and of the oneDNN operator
that `PackedLinears` calls on a prepacked weight, at a range of row counts (the agent's tower multiplies 50
rows per frame), interleaved, with the largest output difference. The operator is called directly, also at
the row counts outside the mode's range (those are what set `PACKED_MIN_ROWS` and `PACKED_MAX_ROWS`). Then
the full-size tower at batch 1, plain and inside the mode (`tower_ms`, `tower_speedup`,
`tower_max_abs_diff`). Last, the agent's two ways to encode its frame on packed weights, interleaved:
`get_image_features` inside the mode (`mode`, the agent before `PackedLinears.image_features`) and
`PackedLinears.image_features`, whose plain blocks run outside it (`blocks_outside_mode`), as `features_ms`
(with plain `get_image_features`), and the whole decision after 100 steps (`benchmarks.agent`) as
`decision_ms`.

    python -m benchmarks.packed_linear [--repeats 20] [--json FILE]
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F

from benchmarks.common import benchmark_main, cpu_description, interleaved
from benchmarks.train_step import full_size_model
from liam_hf.packed_linear import PACKED_MAX_ROWS, PackedLinears

#: (out, in) of the ViT-B-32 tower's linears: attention projections, feed-forward up and down.
SHAPES = ((768, 768), (3072, 768), (768, 3072))
ROWS = (1, 3, 17, 50, 100, 200, 400, 1600)


def _linears(repeats: int) -> dict[str, Any]:
    g = torch.Generator().manual_seed(0)
    out = {}
    for shape in SHAPES:
        weight, bias = torch.randn(*shape, generator=g), torch.randn(shape[0], generator=g)
        for rows in ROWS:
            x = torch.randn(rows, shape[1], generator=g)
            packed_weight = torch.ops.mkldnn._reorder_linear_weight(weight, rows)
            fns = {
                "torch": lambda x=x, w=weight, b=bias: F.linear(x, w, b),
                "packed": lambda x=x, p=packed_weight, b=bias: torch.ops.mkldnn._linear_pointwise(
                    x, p, b, "none", [], ""
                ),
            }
            t = interleaved(fns, repeats)
            gflop = 2 * rows * shape[0] * shape[1] / 1e9
            out[f"{shape[0]}x{shape[1]}, {rows} row(s)"] = {
                "torch_gflops": round(gflop / t["torch"], 1),
                "packed_gflops": round(gflop / t["packed"], 1),
                "packed_speedup": round(t["torch"] / t["packed"], 2),
                "max_abs_diff": float((fns["packed"]() - fns["torch"]()).abs().max()),
            }
    return out


def _in_mode(packed: PackedLinears, model: Any, pixel_values: torch.Tensor) -> torch.Tensor:
    """The agent's frame encoding before `PackedLinears.image_features`: the whole call inside the mode."""
    with packed:
        return model.get_image_features(pixel_values)


@torch.no_grad()
def _agent_paths(repeats: int) -> dict[str, Any]:
    """`features_ms` and `decision_ms`, the mode around the whole call / the plain blocks outside it."""
    from benchmarks.agent import _agent_decision

    model = full_size_model().eval()
    pixels = torch.randn(1, 3, 224, 224)
    packed = PackedLinears()
    fns = {
        "plain": lambda: model.get_image_features(pixels),
        "mode": lambda: _in_mode(packed, model, pixels),
        "blocks_outside_mode": lambda: packed.image_features(model, pixels),
    }
    features = interleaved(fns, repeats)
    decide, _ = _agent_decision(model, 100)
    blocks_outside_mode = PackedLinears.image_features

    def decide_in_mode() -> Any:
        PackedLinears.image_features = _in_mode
        try:
            return decide()
        finally:
            PackedLinears.image_features = blocks_outside_mode

    decision = interleaved({"mode": decide_in_mode, "blocks_outside_mode": decide}, repeats)
    return {
        "features_ms": {name: round(1e3 * t, 2) for name, t in features.items()},
        "features_max_abs_diff": float((fns["blocks_outside_mode"]() - fns["plain"]()).abs().max()),
        "decision_ms": {name: round(1e3 * t, 2) for name, t in decision.items()},
        "decision_speedup": round(decision["mode"] / decision["blocks_outside_mode"], 3),
    }


@torch.no_grad()
def measure(repeats: int) -> dict[str, Any]:
    """GFLOP/s per kernel at each (shape, rows), and the batch-1 tower plain / packed."""
    torch.manual_seed(0)
    tower = full_size_model().eval().clip.visual
    pixels = torch.randn(1, 3, 224, 224)
    mode = PackedLinears()
    reference = tower(pixels)

    def packed() -> torch.Tensor:
        with mode:
            return tower(pixels)

    t = interleaved({"plain": lambda: tower(pixels), "packed": packed}, repeats)
    return {
        **_agent_paths(repeats),
        "cpu": cpu_description(),
        "repeats": repeats,
        "packed_max_rows": PACKED_MAX_ROWS,
        "linears": _linears(repeats),
        "tower_ms": {name: round(1e3 * s, 2) for name, s in t.items()},
        "tower_speedup": round(t["plain"] / t["packed"], 3),
        "tower_max_abs_diff": float((packed() - reference).abs().max()),
        "tower_packed_weights": len(mode),
    }


def main(argv: list[str] | None = None) -> int:
    return benchmark_main(__doc__, measure, argv, repeats=20)


if __name__ == "__main__":
    raise SystemExit(main())
