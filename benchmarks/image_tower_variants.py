"""The ViT-B-32 image tower at batch 1 (the agent's per-frame cost): eager, frozen TorchScript, compiled.

The three are interleaved in one run, each with its largest output difference from eager.

    OMP_NUM_THREADS=1 python -m benchmarks.image_tower_variants [--repeats 7]

What `agent.e2e_peak_fraction` would gain from an exported or compiled tower (BENCHMARKS.md).
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

import torch

from benchmarks.common import interleaved
from benchmarks.train_step import full_size_model


@torch.no_grad()
def measure(repeats: int) -> dict[str, Any]:
    """Median ms per batch-1 frame of each variant, its output difference from eager, compile seconds."""
    torch.manual_seed(0)
    tower = full_size_model().eval().clip.visual
    x = torch.randn(1, 3, 224, 224)
    reference = tower(x)
    frozen = torch.jit.optimize_for_inference(torch.jit.freeze(torch.jit.trace(tower, x).eval()))
    start = time.perf_counter()
    compiled = torch.compile(tower)
    compiled(x)
    compile_s = time.perf_counter() - start
    fns = {"eager": lambda: tower(x), "jit_frozen": lambda: frozen(x), "compiled": lambda: compiled(x)}
    t = interleaved(fns, repeats)
    return {
        "ms": {name: 1e3 * s for name, s in t.items()},
        "speedup_over_eager": {name: t["eager"] / s for name, s in t.items()},
        "max_abs_diff": {name: float((fn() - reference).abs().max()) for name, fn in fns.items()},
        "compile_seconds": compile_s,
        "torch_threads": torch.get_num_threads(),
    }


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7)
    print(json.dumps(measure(parser.parse_args().repeats), indent=2))
