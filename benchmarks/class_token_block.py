"""The CLIP image tower with its last block run from the class token only, against the full tower, in one run.

`get_image_features` runs an open_clip ViT with class-token pooling so (`class_token_image_features`); the
reference is open_clip's own `encode_image`. Interleaved, for the shapes the package runs: the agent's
frame at batch 1 (plain, and inside `PackedLinears` as `LiamAgent` encodes it), the feature cache's batches
of 32 (ViT-B-32 config, random weights), and the demo's 64 px tower on a pre-training batch (128 frames,
forward and backward, as the image-action stage trains it). Each with both FLOP counts and the largest
output difference.

    python -m benchmarks.class_token_block [--repeats 7] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from typing import Any

import torch

from benchmarks.common import cpu_description, interleaved
from benchmarks.train_step import count_flops, full_size_model


def _pair(
    full: Callable[[], torch.Tensor], cls: Callable[[], torch.Tensor], repeats: int, flops: bool = True
) -> dict[str, Any]:
    """Median ms of both, the speedup, the largest output difference and (with `flops`) both FLOP counts.

    FlopCounterMode does not see oneDNN's packed linears, so runs inside `PackedLinears` are not counted.
    """
    t = interleaved({"full": full, "class_token": cls}, repeats)
    out = {
        "full_ms": 1e3 * t["full"],
        "class_token_ms": 1e3 * t["class_token"],
        "speedup": t["full"] / t["class_token"],
        "max_abs_diff": float((full() - cls()).abs().max()),
    }
    if flops:
        out["full_gflop"], out["class_token_gflop"] = (count_flops(fn)[0] / 1e9 for fn in (full, cls))
    return out


def _demo_tower_training(repeats: int) -> dict[str, Any]:
    """The demo's small tower, forward and backward on 128 frames (what each image-action step encodes)."""
    from liam_hf.modeling.configuration_liam import LiamConfig
    from liam_hf.modeling.modeling_liam import LiamForContrastivePretraining

    from liam_hf.commands.demo import DEMO_MODEL

    torch.manual_seed(0)
    model = LiamForContrastivePretraining(LiamConfig(**DEMO_MODEL)).train()
    size = model.config.image_size
    pixels = torch.randn(128, 3, size, size)

    def step(encode: Callable[[torch.Tensor], torch.Tensor]) -> Callable[[], torch.Tensor]:
        def run() -> torch.Tensor:
            features = encode(pixels)
            features.square().sum().backward()
            model.zero_grad(set_to_none=True)
            return features.detach()

        return run

    return _pair(step(model.clip.encode_image), step(model.get_image_features), repeats)


def measure(repeats: int) -> dict[str, Any]:
    """The four comparisons, fp32, the process's threads."""
    from liam_hf.packed_linear import PackedLinears

    torch.manual_seed(0)
    model = full_size_model().eval()
    size = model.config.image_size
    one, batch = torch.randn(1, 3, size, size), torch.randn(32, 3, size, size)
    packed_full, packed_cls = PackedLinears(), PackedLinears()

    def in_mode(mode: PackedLinears, encode: Callable[[torch.Tensor], torch.Tensor]) -> Callable[[], Any]:
        def run() -> torch.Tensor:
            with mode:
                return encode(one)

        return run

    with torch.no_grad():
        out = {
            "batch_1": _pair(
                lambda: model.clip.encode_image(one), lambda: model.get_image_features(one), repeats
            ),
            "batch_1_packed": _pair(
                in_mode(packed_full, model.clip.encode_image),
                in_mode(packed_cls, model.get_image_features),
                repeats,
                flops=False,
            ),
            "batch_32": _pair(
                lambda: model.clip.encode_image(batch), lambda: model.get_image_features(batch), repeats
            ),
        }
    out["demo_tower_128_frames_train"] = _demo_tower_training(repeats)
    return {**out, "cpu": cpu_description()}


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--json", default=None, help="also write the result here")
    args = parser.parse_args()
    result = json.dumps(measure(args.repeats), indent=2)
    print(result)
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            f.write(result + "\n")
