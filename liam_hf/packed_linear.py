"""oneDNN's prepacked weights for the few-row linears of a frozen module run on a CPU.

The agent encodes one frame at a time: the ViT-B-32 image tower then multiplies 50 token rows by each of its
72 weight matrices. torch's fp32 kernel runs that shape at about two thirds of its large-matrix speed; oneDNN
on a weight reordered once into its blocked layout runs it faster (`benchmarks/BENCHMARKS.md`, "prepacked
image tower"), and loses to torch's kernel on a few hundred rows. Inside `PackedLinears`, `F.linear` takes
oneDNN's kernel on a prepacked copy of its weight where that pays (float32 on a CPU, `PACKED_MIN_ROWS` to
`PACKED_MAX_ROWS` rows, no gradient to compute), and torch's own everywhere else. A convolution whose
kernel equals its stride (a ViT's patch embedding) is the same linear on the image's patches, and is run so.
The outputs equal `F.linear`'s up to float rounding (a different summation order).

A packed copy is made on first use of a weight and kept with a reference to the weight: while the entry
lives, no other tensor can take the weight's memory address, the key of the lookup. A weight changed in place
(an optimiser step, `load_state_dict`) changes its version counter, and the copy is packed again.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch.overrides import TorchFunctionMode

from liam_hf.modeling.modeling_liam import (
    linear_on_packed_weight,
    onednn_packing_available,
    pack_linear_weight,
)

#: The input rows for which the packed kernel is used. The tower's weight shapes on 2 threads of an AMD EPYC
#: without AVX-512 (`python -m benchmarks.packed_linear`): packed 2.1 to 2.8x torch's speed at 3 rows, 1.5 to
#: 1.9x at 17, 1.1 to 1.2x at 50, equal at 100, slower at 1 row and from 200 rows on.
PACKED_MIN_ROWS = 2
PACKED_MAX_ROWS = 64


def _pair(value: Any) -> tuple:
    """A conv2d argument (an int or a pair) as a pair."""
    return tuple(value) if isinstance(value, list | tuple) else (value, value)


def _needs_grad(*tensors: torch.Tensor | None) -> bool:
    return torch.is_grad_enabled() and any(t is not None and t.requires_grad for t in tensors)


class PackedLinears(TorchFunctionMode):
    """A torch function mode: `F.linear` on prepacked oneDNN weights where that is faster.

    Use it around inference calls (`with packed: model.get_image_features(pixels)`); one instance keeps its
    packed copies across calls, so each weight is packed once.
    """

    def __init__(self, min_rows: int = PACKED_MIN_ROWS, max_rows: int = PACKED_MAX_ROWS) -> None:
        super().__init__()
        if not onednn_packing_available():
            raise RuntimeError("PackedLinears needs a torch build with oneDNN (torch.backends.mkldnn)")
        self.min_rows, self.max_rows = min_rows, max_rows
        #: (data_ptr, shape, stride) -> (the weight, its version when packed, the packed copy)
        self._packed: dict[tuple, tuple[torch.Tensor, int, torch.Tensor]] = {}

    def __len__(self) -> int:
        return len(self._packed)

    def __getstate__(self) -> dict[str, Any]:
        """A copy or pickle without the packed weights, which are packed again on first use.

        oneDNN's opaque tensors have no storage to copy.
        """
        return {**self.__dict__, "_packed": {}}

    def __deepcopy__(self, memo: dict) -> PackedLinears:
        return PackedLinears(self.min_rows, self.max_rows)

    def _packable(self, x: torch.Tensor, rows: int, weight: torch.Tensor, bias: torch.Tensor | None) -> bool:
        """Whether `rows` rows of `x` times the 2-D `weight` take the packed kernel (module docstring).

        An inference tensor (made under `torch.inference_mode`) keeps no version counter, so its weight is
        not packed.
        """
        tensors = (x, weight) if bias is None else (x, weight, bias)
        return (
            all(t.device.type == "cpu" and t.dtype == torch.float32 for t in tensors)
            and weight.ndim == 2
            and (bias is None or (bias.ndim == 1 and bias.shape[0] == weight.shape[0]))
            and self.min_rows <= rows <= self.max_rows
            and not _needs_grad(x, weight, bias)
            and not weight.is_inference()
        )

    def _packed_weight(self, weight: torch.Tensor, rows: int) -> torch.Tensor:
        key = (weight.data_ptr(), tuple(weight.shape), tuple(weight.stride()))
        entry = self._packed.get(key)
        if entry is None or entry[1] != weight._version:
            packed = pack_linear_weight(weight, rows)
            entry = (weight, weight._version, packed)
            self._packed[key] = entry
        return entry[2]

    def _linear(self, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
        rows = x.numel() // x.shape[-1]
        flat = x.reshape(rows, x.shape[-1]).contiguous()
        packed = self._packed_weight(weight, rows)
        out = linear_on_packed_weight(flat, packed, bias)
        return out.view(*x.shape[:-1], weight.shape[0])

    def _patch_conv(self, args: tuple, kwargs: dict) -> torch.Tensor | None:
        """`F.conv2d` with kernel == stride, no padding, dilation or groups, as a linear on the patches.

        None where the call is not of that kind (or the linear would not take the packed kernel).
        """
        names = ("input", "weight", "bias", "stride", "padding", "dilation", "groups")
        call = {**dict(zip(names, args, strict=False)), **kwargs}
        x, weight, bias = call["input"], call["weight"], call.get("bias")
        if x.ndim != 4 or weight.ndim != 4 or x.shape[1] != weight.shape[1]:
            return None
        kh, kw = weight.shape[-2:]
        plain = (
            _pair(call.get("stride", 1)) == (kh, kw)
            and _pair(call.get("padding", 0)) == (0, 0)
            and _pair(call.get("dilation", 1)) == (1, 1)
            and call.get("groups", 1) == 1
            and x.shape[2] % kh == 0
            and x.shape[3] % kw == 0
        )
        n, c, h, w = x.shape
        flat_weight = weight.reshape(weight.shape[0], -1)
        if not plain or not self._packable(x, n * (h // kh) * (w // kw), flat_weight, bias):
            return None
        patches = x.reshape(n, c, h // kh, kh, w // kw, kw).permute(0, 2, 4, 1, 3, 5).reshape(-1, c * kh * kw)
        out = self._linear(patches, flat_weight, bias)
        return out.view(n, h // kh, w // kw, weight.shape[0]).permute(0, 3, 1, 2)

    def __torch_function__(self, func: Any, types: Any, args: tuple = (), kwargs: dict | None = None) -> Any:
        kwargs = kwargs or {}
        if func is F.linear:
            x, weight = args[0], args[1]
            bias = args[2] if len(args) > 2 else kwargs.get("bias")
            width = x.shape[-1] if x.ndim else 0
            matches = width > 0 and weight.ndim == 2 and width == weight.shape[1]
            if matches and self._packable(x, x.numel() // width, weight, bias):
                return self._linear(x, weight, bias)
        elif func is F.conv2d:
            out = self._patch_conv(args, kwargs)
            if out is not None:
                return out
        return func(*args, **kwargs)
