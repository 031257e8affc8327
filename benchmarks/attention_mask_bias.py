"""Training attention with the mask added in place, against the masked copy it replaced, in one run.

On a CPU with attention dropout, `LiamAttention` computes its softmax explicitly. It used to mask the scores
with `masked_fill`, a new (B, heads, N, N) tensor whose backward makes another; it now adds the mask as a
0 / -inf bias in place, which is the same numbers (x + 0 = x, x - inf = -inf) with neither copy. Interleaved:
the `train_step` section's optimisation step (paper-size model, 16 ALFRED-length episodes, map on) and the
demo model's end-to-end step (8 episodes), each with the reference patched in, and the largest difference of
the loss and of every gradient between the two.

    python -m benchmarks.attention_mask_bias [--repeats 5] [--json FILE]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
from collections.abc import Callable, Iterator
from typing import Any

import torch

from benchmarks.common import alfred_train_lengths, cpu_description, interleaved, sample_lengths
from benchmarks.dropout_masks import demo_model
from benchmarks.train_step import episode_batch, full_size_model, step_fn


def masked_copy_forward(
    self: Any,
    hidden_states: torch.Tensor,
    attention_mask: torch.Tensor,
    past_key: torch.Tensor | None = None,
    past_value: torch.Tensor | None = None,
    eager: bool = False,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, None]:
    """`LiamAttention.forward`'s training path before this change: the scores masked into a copy."""
    from liam_hf.modeling.modeling_liam import dropout

    batch, length, width = hidden_states.shape

    def heads(x: torch.Tensor) -> torch.Tensor:
        return x.view(batch, length, self.num_heads, self.head_dim).transpose(1, 2)

    query, key = heads(self.q_proj(hidden_states)), heads(self.k_proj(hidden_states))
    value = heads(self.v_proj(hidden_states))
    scores = (query / math.sqrt(self.head_dim)) @ key.transpose(-1, -2)
    scores = scores.masked_fill(~attention_mask.unsqueeze(1), float("-inf"))
    probs = torch.softmax(scores.float(), dim=-1).to(query.dtype)
    out = dropout(probs, self.dropout, self.training) @ value
    return self.out_proj(out.transpose(1, 2).reshape(batch, length, width)), key, value, None


@contextlib.contextmanager
def masked_copy(model: Any) -> Iterator[None]:
    """Every attention of `model` on the reference path inside the block."""
    from liam_hf.modeling.modeling_liam import LiamAttention

    modules = [m for m in model.modules() if isinstance(m, LiamAttention)]
    for m in modules:
        m.forward = masked_copy_forward.__get__(m)
    try:
        yield
    finally:
        for m in modules:
            del m.forward


def _gradients(model: Any, batch: dict[str, torch.Tensor]) -> tuple[float, dict[str, torch.Tensor]]:
    model.zero_grad(set_to_none=True)
    torch.manual_seed(0)  # the same dropout masks
    loss = model(**batch).loss
    loss.backward()
    return float(loss), {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}


def compare(model: Any, lengths: list[int], repeats: int) -> dict[str, Any]:
    """Median step seconds of both ways, the speedup, and the largest loss and gradient differences."""
    batch = episode_batch(model, lengths)
    model.train()
    new_loss, new_grads = _gradients(model, batch)
    with masked_copy(model):
        old_loss, old_grads = _gradients(model, batch)
    step = step_fn(model, batch)

    def reference() -> float:
        with masked_copy(model):
            return step()

    t = interleaved({"masked_copy": reference, "mask_bias": step}, repeats)
    return {
        "episode_lengths": lengths,
        "masked_copy_step_s": t["masked_copy"],
        "mask_bias_step_s": t["mask_bias"],
        "speedup": t["masked_copy"] / t["mask_bias"],
        "loss_abs_diff": abs(new_loss - old_loss),
        "max_abs_grad_diff": max(float((new_grads[n] - old_grads[n]).abs().max()) for n in new_grads),
    }


def measure(repeats: int) -> dict[str, Any]:
    """Both steps, the paper-size one and the demo's."""
    lengths = alfred_train_lengths()
    runs: dict[str, Callable[[], Any]] = {
        "train_step": lambda: compare(full_size_model(), sample_lengths(lengths, 16), repeats),
        "demo_end_to_end_step": lambda: compare(demo_model(), sample_lengths(lengths, 8), repeats),
    }
    return {name: run() for name, run in runs.items()}


def main() -> None:
    """Run the comparison and print (or write) the JSON."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--json", help="also write the result here")
    args = parser.parse_args()
    result = {"machine": cpu_description(), **measure(args.repeats)}
    text = json.dumps(result, indent=2)
    print(text)
    if args.json:
        with open(args.json, "w") as f:
            f.write(text + "\n")


if __name__ == "__main__":
    main()
