"""oneDNN's prepacked weights for the few-row linears of a frozen module run on a CPU.

The agent encodes one frame at a time: the ViT-B-32 image tower then multiplies 50 token rows by each of its
72 weight matrices. torch's fp32 kernel runs that shape at about two thirds of its large-matrix speed; oneDNN
on a weight reordered once into its blocked layout runs it faster (`benchmarks/BENCHMARKS.md`, "prepacked
image tower"), and loses to torch's kernel on a few hundred rows. Inside `PackedLinears`, `F.linear` takes
oneDNN's kernel on a prepacked copy of its weight where that pays (float32 on a CPU, `PACKED_MIN_ROWS` to
`PACKED_MAX_ROWS` rows, no gradient to compute), and torch's own everywhere else. A convolution whose
kernel equals its stride (a ViT's patch embedding) is the same linear on the image's patches, and is run so.
The outputs equal `F.linear`'s up to float rounding (a different summation order).

A torch function mode sees every torch call made inside it: about 3% of the batch-1 tower's time in Python.
`PackedLinears.image_features` therefore runs the plain blocks of a class-token ViT outside the mode, with
their products called on the packed weights directly (`plain_vit_block`); the patch embedding and the
class-token block run inside it.

A packed copy is made on first use of a weight and kept with a reference to the weight: while the entry
lives, no other tensor can take the weight's memory address, the key of the lookup. A weight changed in place
(an optimiser step, `load_state_dict`) changes its version counter, and the copy is packed again.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import nn
from torch.overrides import TorchFunctionMode

from liam_hf.modeling.modeling_liam import (
    class_token_readout,
    fused_qkv_block,
    reads_class_token_only,
    self_attention_block,
)

#: The input rows for which the packed kernel is used. The tower's weight shapes on 2 threads of an AMD EPYC
#: without AVX-512 (`python -m benchmarks.packed_linear`): packed 2.1 to 2.8x torch's speed at 3 rows, 1.5 to
#: 1.9x at 17, 1.1 to 1.2x at 50, equal at 100, slower at 1 row and from 200 rows on.
PACKED_MIN_ROWS = 2
PACKED_MAX_ROWS = 64


def packing_available() -> bool:
    """True when this torch build has oneDNN and the two operators the packed path calls."""
    ops = torch.ops.mkldnn
    return (
        torch.backends.mkldnn.is_available()
        and hasattr(ops, "_reorder_linear_weight")
        and hasattr(ops, "_linear_pointwise")
    )


def _pair(value: Any) -> tuple:
    """A conv2d argument (an int or a pair) as a pair."""
    return tuple(value) if isinstance(value, list | tuple) else (value, value)


def _needs_grad(*tensors: torch.Tensor | None) -> bool:
    return torch.is_grad_enabled() and any(t is not None and t.requires_grad for t in tensors)


def plain_vit_block(block: nn.Module) -> bool:
    """Whether `block` is an open_clip ViT block in eval mode that `PackedLinears` may run by its products.

    That is a `fused_qkv_block` with scaled dot-product attention and none of the optional parts (query / key
    norms, scaled cosine attention, head scales, inner norm), and an MLP of `c_fc`, `gelu`, `c_proj`: the
    block whose `self_attention_block` is exactly what `PackedLinears._block` computes.
    """
    if not fused_qkv_block(block):
        return False
    attention, mlp = block.attn, block.mlp
    return (
        not block.training
        and not attention.training
        and attention.use_sdpa
        and attention.logit_scale is None
        and attention.head_scale is None
        and all(type(m) is nn.Identity for m in (attention.ln_q, attention.ln_k, attention.ln_inner))
        and isinstance(mlp, nn.Sequential)
        and list(mlp._modules) == ["c_fc", "gelu", "c_proj"]
    )


class PackedLinears(TorchFunctionMode):
    """A torch function mode: `F.linear` on prepacked oneDNN weights where that is faster.

    Use it around inference calls (`with packed: model.get_image_features(pixels)`), or for a LIAM model's
    image features call `packed.image_features(model, pixels)`, which runs a ViT's plain blocks outside the
    mode; one instance keeps its packed copies across calls, so each weight is packed once.
    """

    def __init__(self, min_rows: int = PACKED_MIN_ROWS, max_rows: int = PACKED_MAX_ROWS) -> None:
        super().__init__()
        if not packing_available():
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
            packed = torch.ops.mkldnn._reorder_linear_weight(weight.detach().contiguous(), rows)
            entry = (weight, weight._version, packed)
            self._packed[key] = entry
        return entry[2]

    def linear(self, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None = None) -> torch.Tensor:
        """`F.linear(x, weight, bias)`, on the packed weight where the mode would take it."""
        if x.ndim and self._packable(x, x.numel() // x.shape[-1], weight, bias):
            return self._linear(x, weight, bias)
        return F.linear(x, weight, bias)

    def image_features(self, model: nn.Module, pixel_values: torch.Tensor) -> torch.Tensor:
        """`model.get_image_features(pixel_values)` (fp32, no gradient) on packed weights.

        For a class-token ViT the plain blocks run outside the mode (module docstring); any other tower, and
        any call with a gradient to compute, runs `get_image_features` inside the mode as it is.
        """
        visual = getattr(model.clip, "visual", None)
        fp32 = pixel_values.dtype == model.dtype == torch.float32
        if visual is None or not fp32 or torch.is_grad_enabled() or not reads_class_token_only(visual):
            with self:
                return model.get_image_features(pixel_values)
        model.check_pixel_values(pixel_values)
        with self:
            x = visual._embeds(pixel_values)
        for block in visual.transformer.resblocks[:-1]:
            if plain_vit_block(block):
                x = self._block(block, x)
            else:
                with self:
                    x = self_attention_block(block, x)
        with self:
            return class_token_readout(visual, x)

    def _block(self, block: nn.Module, x: torch.Tensor) -> torch.Tensor:
        """`self_attention_block(block, x)` of a `plain_vit_block`, its four products on packed weights."""
        attention, mlp = block.attn, block.mlp
        n, length, width = x.shape
        qkv = self.linear(block.ln_1(x), attention.in_proj_weight, attention.in_proj_bias)
        q, k, v = (
            t.reshape(n, length, attention.num_heads, attention.head_dim).transpose(1, 2)
            for t in qkv.chunk(3, dim=-1)
        )
        heads = F.scaled_dot_product_attention(q, k, v, scale=attention.scale)
        heads = heads.transpose(1, 2).reshape(n, length, width)
        x = x + block.ls_1(self.linear(heads, attention.out_proj.weight, attention.out_proj.bias))
        hidden = mlp.gelu(self.linear(block.ln_2(x), mlp.c_fc.weight, mlp.c_fc.bias))
        return x + block.ls_2(self.linear(hidden, mlp.c_proj.weight, mlp.c_proj.bias))

    def _linear(self, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
        rows = x.numel() // x.shape[-1]
        flat = x.reshape(rows, x.shape[-1]).contiguous()
        packed = self._packed_weight(weight, rows)
        out = torch.ops.mkldnn._linear_pointwise(flat, packed, bias, "none", [], "")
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
