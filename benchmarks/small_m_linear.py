"""fp32 linear layers at the agent's row counts: three kernels, with the weight in the CPU's cache and not.

A cached agent step pushes 1 row (the map encoder's last linear) or 3 rows (the frame, action and map tokens
of the step) through each linear of the fusion part, and its 127 MB of weights do not stay in the CPU's cache
from one linear to the next. This times, for the full-size model's weight shapes, `torch.nn.functional.linear`
(`x @ W^T`, MKL on x86), `W @ x^T` (what `LiamLinear` runs for up to `FEW_ROWS` rows on a CPU) and oneDNN's
linear on prepacked weights (`PackedLinears.linear`), interleaved, as GB/s of weights read (a kernel that
reads each weight once per call is at the machine's read bandwidth), with the largest difference of each
output from torch's. "warm": ten calls in a row on the same weight; "cold": a 64 MB copy before each call
pushes the weight out of the cache first, as in a cached step. Last, the full-size model's cached step after
100 steps (`benchmarks.agent`), interleaved with `LiamLinear` on its `W @ x^T` path and on `nn.Linear`'s:
`step_ms` and `step_speedup`.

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
#: Bytes copied before a cold call: more than the last-level cache of the CPUs measured (32 MB).
EVICT_BYTES = 64 * 2**20
OTHERS = ("w_xt", "onednn")  # the kernels compared with torch's


def kernels(weight: torch.Tensor, bias: torch.Tensor, x: torch.Tensor) -> dict[str, Callable[[], Any]]:
    """The three fp32 linear kernels on the same weight and input.

    "onednn" is `PackedLinears.linear`, the agent's image-tower kernel, on a weight packed for these rows.
    """
    from liam_hf.packed_linear import PackedLinears

    packed = PackedLinears(min_rows=1)
    packed.linear(x, weight, bias)
    if len(packed) != 1:
        raise RuntimeError(
            f"PackedLinears did not pack the {tuple(weight.shape)} weight at {x.shape[0]} rows"
        )
    return {
        "torch": lambda: torch.nn.functional.linear(x, weight, bias),
        "w_xt": lambda: torch.addmm(bias.unsqueeze(1), weight, x.t()).t(),
        "onednn": lambda: packed.linear(x, weight, bias),
    }


def _rates(
    fns: dict[str, Callable[[], Any]], mb: float, repeats: int, evict: Callable[[], Any] | None
) -> dict[str, float]:
    """GB/s of weights read per kernel: ten warm calls per timing, or one call after evicting the cache."""
    if evict is None:
        calls = {name: (lambda f=f: [f() for _ in range(10)]) for name, f in fns.items()}
        times = interleaved(calls, repeats)
        return {name: mb * 10 / 1e3 / t for name, t in times.items()}
    evict_s = interleaved({"evict": evict}, repeats)["evict"]
    calls = {name: (lambda f=f: (evict(), f())) for name, f in fns.items()}
    times = interleaved(calls, repeats)
    return {name: mb / 1e3 / max(t - evict_s, 1e-9) for name, t in times.items()}


def measure(repeats: int) -> dict[str, Any]:
    """GB/s of weights read per kernel, (shape, rows, cache state), and each output's largest difference."""
    out: dict[str, Any] = {"cpu": cpu_description(), "repeats": repeats, "linears": {}}
    g = torch.Generator().manual_seed(0)
    source = torch.empty(EVICT_BYTES // 4).normal_(generator=g)
    target = torch.empty_like(source)
    for rows in ROWS:
        for shape in SHAPES:
            weight, bias = torch.randn(*shape, generator=g), torch.randn(shape[0], generator=g)
            x = torch.randn(rows, shape[1], generator=g)
            fns = kernels(weight, bias, x)
            mb = weight.numel() * weight.element_size() / 1e6
            reference = fns["torch"]()
            for state, evict in (("warm", None), ("cold", lambda: target.copy_(source))):
                rates = _rates(fns, mb, repeats, evict)
                out["linears"][f"{shape[0]}x{shape[1]}, {rows} row(s), {state}"] = {
                    **{f"{name}_gb_per_s": round(rate, 1) for name, rate in rates.items()},
                    **{f"{name}_speedup": round(rates[name] / rates["torch"], 2) for name in OTHERS},
                    **{
                        f"{name}_max_abs_diff": float((fns[name]() - reference).abs().max())
                        for name in OTHERS
                    },
                }
    out["step_ms"] = _step_times(repeats)
    out["step_speedup"] = round(out["step_ms"]["nn_linear"] / out["step_ms"]["liam_linear"], 3)
    return out


def _step_times(repeats: int) -> dict[str, float]:
    """Median ms of the full-size cached step with LiamLinear's few-row path, and with nn.Linear's forward."""
    from liam_hf.modeling import modeling_liam

    from benchmarks.agent import step_pair
    from benchmarks.train_step import full_size_model

    cached, _, _ = step_pair(full_size_model().eval(), 100)
    few_rows = modeling_liam.LiamLinear.forward

    def with_forward(forward: Callable[..., Any]) -> Callable[[], Any]:
        def run() -> Any:
            modeling_liam.LiamLinear.forward = forward
            try:
                return cached()
            finally:
                modeling_liam.LiamLinear.forward = few_rows

        return run

    times = interleaved(
        {"liam_linear": with_forward(few_rows), "nn_linear": with_forward(torch.nn.Linear.forward)}, repeats
    )
    return {name: round(1e3 * t, 3) for name, t in times.items()}


def main(argv: list[str] | None = None) -> int:
    return benchmark_main(__doc__, measure, argv, repeats=50)


if __name__ == "__main__":
    raise SystemExit(main())
