"""fp32 linear layers at the agent's row counts: torch's default kernel against oneDNN's, and the weight read.

A cached agent step pushes 1 row (the map encoder's last linear) or 3 rows (the frame, action and map tokens
of the step) through each linear of the fusion part. This times, for the full-size model's weight shapes,
`torch.nn.functional.linear` (MKL on x86) and oneDNN's linear on prepacked weights, interleaved, as GB/s of
weights read (a kernel that reads each weight once per call is at the machine's read bandwidth), with the
largest difference of their outputs.

    python -m benchmarks.small_m_linear [--repeats 50] [--json FILE]
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch

from benchmarks.common import benchmark_main, cpu_description, interleaved

#: (out, in) of the fusion part's linears: attention and feed-forward (hidden 768), the map encoder's last.
SHAPES = ((768, 768), (2304, 768), (768, 28800))
ROWS = (1, 3)


def kernels(weight: torch.Tensor, bias: torch.Tensor, x: torch.Tensor) -> dict[str, Callable[[], Any]]:
    """The two fp32 linear kernels on the same weight and input."""
    packed = weight.to_mkldnn()
    return {
        "torch": lambda: torch.nn.functional.linear(x, weight, bias),
        "onednn": lambda: torch._C._nn.mkldnn_linear(x.to_mkldnn(), packed, bias).to_dense(),
    }


def measure(repeats: int) -> dict[str, Any]:
    """GB/s of weights read by each kernel per (shape, rows), and the largest output difference."""
    out: dict[str, Any] = {"cpu": cpu_description(), "repeats": repeats, "linears": {}}
    g = torch.Generator().manual_seed(0)
    for rows in ROWS:
        for shape in SHAPES:
            weight, bias = torch.randn(*shape, generator=g), torch.randn(shape[0], generator=g)
            x = torch.randn(rows, shape[1], generator=g)
            fns = kernels(weight, bias, x)
            calls = {name: (lambda f=f: [f() for _ in range(10)]) for name, f in fns.items()}
            times = interleaved(calls, repeats)
            mb = weight.numel() * weight.element_size() / 1e6
            out["linears"][f"{shape[0]}x{shape[1]}, {rows} row(s)"] = {
                **{f"{name}_gb_per_s": round(mb * 10 / 1e3 / t, 1) for name, t in times.items()},
                "onednn_speedup": round(times["torch"] / times["onednn"], 2),
                "max_abs_diff": float((fns["torch"]() - fns["onednn"]()).abs().max()),
            }
    return out


def main(argv: list[str] | None = None) -> int:
    return benchmark_main(__doc__, measure, argv, repeats=50)


if __name__ == "__main__":
    raise SystemExit(main())
