"""`eval_mode` switching only the submodules in training mode, against switching every submodule, one run.

`LiamAgent` enters `eval_mode` twice per decision (around the frame's image tower and in `model.step`), on a
model that is already in eval mode. Before 30423d4 it assigned `training` twice to each of the paper-size
model's 455 modules; now it walks them once and switches only those in training mode. Interleaved in one
process: entering and leaving the context on the full-size model (`context_us`), and the agent's whole
decision after 100 steps (`benchmarks.agent`) with each (`decision_ms`).

    python -m benchmarks.eval_mode [--repeats 15] [--json FILE]
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from typing import Any

from torch import nn

from benchmarks.common import benchmark_main, cpu_description, interleaved


@contextlib.contextmanager
def switch_every_module(module: nn.Module) -> Iterator[None]:
    """`eval_mode` before 30423d4: every submodule set to eval and given back its flag."""
    modules = list(module.modules())
    modes = [m.training for m in modules]
    for m in modules:
        m.training = False
    try:
        yield
    finally:
        for m, mode in zip(modules, modes, strict=True):
            m.training = mode


def _with_eval_mode(fn: Callable[[], Any], context: Any) -> Callable[[], Any]:
    """`fn` run with `context` as the `eval_mode` of the agent and of the model's step."""
    from liam_hf.modeling import modeling_liam

    from liam_hf import agent

    def run() -> Any:
        kept = modeling_liam.eval_mode
        agent.eval_mode = modeling_liam.eval_mode = context
        try:
            return fn()
        finally:
            agent.eval_mode = modeling_liam.eval_mode = kept

    return run


def measure(repeats: int) -> dict[str, Any]:
    """Both figures, fp32, the process's threads."""
    from liam_hf.modeling.modeling_liam import eval_mode

    from benchmarks.agent import _agent_decision
    from benchmarks.train_step import full_size_model

    model = full_size_model().eval()

    def enter_and_leave(context: Any) -> Callable[[], None]:
        def run() -> None:
            for _ in range(10):
                with context(model):
                    pass

        return run

    contexts = {"every_module": switch_every_module, "training_only": eval_mode}
    t = interleaved({name: enter_and_leave(c) for name, c in contexts.items()}, repeats)
    decide, _ = _agent_decision(model, 100)
    d = interleaved({name: _with_eval_mode(decide, c) for name, c in contexts.items()}, repeats)
    return {
        "modules": len(list(model.modules())),
        "context_us": {name: round(1e5 * s, 1) for name, s in t.items()},
        "decision_ms": {name: round(1e3 * s, 2) for name, s in d.items()},
        "decision_speedup": round(d["every_module"] / d["training_only"], 3),
        "cpu": cpu_description(),
    }


def main(argv: list[str] | None = None) -> int:
    return benchmark_main(__doc__, measure, argv, repeats=15)


if __name__ == "__main__":
    raise SystemExit(main())
