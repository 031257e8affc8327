"""LIAM models (docs/design.md 1).

CLIP encoders, adapters, the fusion Transformer with a key/value cache, the action-prediction heads and the
two contrastive pre-training objectives.

Copied beside saved weights as remote code: imports only torch, transformers, open_clip and this package
(relative imports).
"""

from __future__ import annotations

import contextlib
import copy
import hashlib
import json
import math
import os
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from transformers import PreTrainedModel
from transformers import initialization as init
from transformers.activations import ACT2FN
from transformers.utils import ModelOutput

from .configuration_liam import LiamConfig, lookup_open_clip_config
from .vocabulary_liam import IGNORE_INDEX

#: Modality types of the fusion tokens (ViLT-style type embedding, docs/design.md 1.3).
TOKEN_LANGUAGE, TOKEN_FRAME, TOKEN_ACTION, TOKEN_MAP = 0, 1, 2, 3


# =================================================================================================
# open_clip backbone
# =================================================================================================


def build_open_clip_model(clip_model_config: dict[str, Any]) -> nn.Module:
    """Construct the open_clip model class for a config dict, as open_clip's factory picks it.

    `open_clip.create_model` is not used: it moves the model to a device, which fails on the meta device that
    `from_pretrained` builds on. No weights are downloaded (timm / HF towers are built without their weights).
    """
    import open_clip.model as oc_model

    cfg = copy.deepcopy(clip_model_config)
    cfg.pop("preprocess_cfg", None)
    if "audio_cfg" in cfg or "multimodal_cfg" in cfg:
        raise ValueError(
            "clip_model_config describes an audio / captioning open_clip model (audio_cfg / multimodal_cfg); "
            "LIAM needs a CLIP image + text model"
        )
    vision_cfg = cfg.setdefault("vision_cfg", {})
    text_cfg = cfg.setdefault("text_cfg", {})
    if "timm_model_name" in vision_cfg:
        vision_cfg["timm_model_pretrained"] = False
    if "hf_model_name" in text_cfg:
        text_cfg["hf_model_pretrained"] = False
    custom_text = (
        bool(cfg.pop("custom_text", False))
        or "hf_model_name" in text_cfg
        or text_cfg.get("text_arch") == "modern"
        or bool(text_cfg.get("variable_text", False))
    )
    model_class = oc_model.CustomTextCLIP if custom_text else oc_model.CLIP
    model = model_class(**cfg)
    for module in model.modules():
        module._liam_clip_module = True  # _init_weights leaves open_clip's own initialisation alone
    return model


def rebuild_open_clip_buffers(clip: nn.Module) -> None:
    """Recompute open_clip's non-persistent buffers (the text tower's causal `attn_mask`).

    They are not saved, so `from_pretrained` (which builds on the meta device) leaves them uninitialised.
    """
    from open_clip.transformer import TextTransformer

    for module in clip.modules():
        mask = getattr(module, "attn_mask", None)
        if not isinstance(mask, torch.Tensor) or "attn_mask" not in getattr(module, "_buffers", {}):
            continue
        if isinstance(module, TextTransformer):
            length = module.num_pos
        else:
            length = module.positional_embedding.shape[0]
        causal = torch.full((length, length), float("-inf")).triu_(1)
        device = mask.device if mask.device.type != "meta" else module.positional_embedding.device
        module._buffers["attn_mask"] = causal.to(device=device, dtype=mask.dtype)


def load_open_clip_state_dict(path: str) -> dict[str, torch.Tensor]:
    """Read an open_clip checkpoint file.

    Safetensors, or `torch.load(weights_only=True)` (never a free pickle).
    """
    from open_clip.factory import load_state_dict

    try:
        state_dict = load_state_dict(str(path), device="cpu", weights_only=True)
    except Exception as err:
        raise ValueError(
            f"could not read open_clip weights from {path}: {err} (only safetensors files and plain tensor "
            "checkpoints are accepted; arbitrary pickles are refused)"
        ) from err
    if not isinstance(state_dict, dict) or not all(isinstance(v, torch.Tensor) for v in state_dict.values()):
        raise ValueError(f"{path} does not hold a state dict of tensors")
    return state_dict


def load_clip_weights(clip: nn.Module, state_dict: dict[str, torch.Tensor], source: str, name: str) -> None:
    """Load open_clip weights into `clip`, with a clear error naming the file and what does not fit."""
    from open_clip.model import convert_to_custom_text_state_dict

    if "positional_embedding" in state_dict and not hasattr(clip, "positional_embedding"):
        state_dict = convert_to_custom_text_state_dict(state_dict)
    expected = clip.state_dict()
    for key in ("logit_scale", "logit_bias"):
        if key in state_dict and key in expected and state_dict[key].ndim != expected[key].ndim:
            state_dict[key] = state_dict[key].reshape(expected[key].shape)
    missing = [k for k in expected if k not in state_dict]
    unexpected = [k for k in state_dict if k not in expected]
    mismatched = [
        f"{k}: checkpoint {tuple(state_dict[k].shape)} vs model {tuple(expected[k].shape)}"
        for k in expected
        if k in state_dict and state_dict[k].shape != expected[k].shape
    ]
    if missing or unexpected or mismatched:

        def _few(items: list[str]) -> str:
            return f"{items[:8]}{' ...' if len(items) > 8 else ''} ({len(items)})"

        raise ValueError(
            f"the weights in {source} do not fit the open_clip architecture {name!r}: missing keys "
            f"{_few(missing)}, unexpected keys {_few(unexpected)}, shape mismatches {_few(mismatched)}"
        )
    clip.load_state_dict(state_dict, strict=True)


def resolve_open_clip_pretrained(name: str, pretrained: str) -> tuple[str, dict[str, Any]]:
    """A local checkpoint file, or an open_clip pretrained tag (downloaded: nothing else downloads).

    Returns the file path and the tag's preprocessing / architecture settings ({} for a local file).
    """
    import open_clip

    if os.path.isfile(pretrained):
        return pretrained, {}
    tag_cfg = open_clip.get_pretrained_cfg(name, pretrained)
    if not tag_cfg:
        raise ValueError(
            f"pretrained={pretrained!r} is neither an existing file nor an open_clip pretrained tag of "
            f"{name!r}; tags: {open_clip.list_pretrained_tags_by_model(name)}"
        )
    path = open_clip.download_pretrained(tag_cfg)
    extra = {k: tag_cfg[k] for k in ("mean", "std", "interpolation", "resize_mode") if k in tag_cfg}
    if "quick_gelu" in tag_cfg:
        extra["quick_gelu"] = tag_cfg["quick_gelu"]
    return path, extra


def _pooled_image(output: Any) -> torch.Tensor:
    if isinstance(output, (tuple, list)):
        output = output[0]
    if isinstance(output, dict):
        output = output.get("image_features", next(iter(output.values())))
    return output


def reads_class_token_only(visual: nn.Module) -> bool:
    """Whether `visual` is an open_clip ViT whose pooled output reads only the class token's row.

    True for the plain `VisionTransformer` with class-token pooling (`pool_type` "tok", no attentional pooler,
    no token outputs, no gradient checkpointing) whose last block is a self-attention
    `ResidualAttentionBlock`: then only the class token's row of the last block is needed
    (`class_token_image_features`). Other towers (ResNets, timm models, ...) give False.
    """
    try:
        from open_clip.transformer import Attention, ResidualAttentionBlock, VisionTransformer
    except ImportError:
        return False
    if type(visual) is not VisionTransformer:
        return False
    if visual.attn_pool is not None or visual.pool_type != "tok" or visual.output_tokens:
        return False
    if visual.transformer.grad_checkpointing or not len(visual.transformer.resblocks):
        return False
    last = visual.transformer.resblocks[-1]
    return (
        type(last) is ResidualAttentionBlock
        and type(last.attn) is Attention
        and not hasattr(last, "ln_1_kv")
        and all(hasattr(visual, name) for name in ("_embeds", "_pool"))
    )


def self_attention_block(block: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """`block(x)` of an open_clip `ResidualAttentionBlock`, with one product for its queries, keys and values.

    open_clip's block hands its own input to `Attention` as the keys and values too, and `Attention` then
    projects the three with three products of a third of `in_proj_weight` each; called with the input alone
    it takes one product of the whole weight: the same arithmetic per output (equal up to float rounding),
    faster on the agent's 50 rows and the feature cache's batches (benchmarks/fused_qkv.py). With a gradient
    to compute, and for any other block, the block runs as it is, so training steps the tower exactly as
    open_clip's own block does.
    """
    if torch.is_grad_enabled() or not fused_qkv_block(block):
        return block(x)
    x = x + block.ls_1(block.attn(block.ln_1(x)))
    return x + block.ls_2(block.mlp(block.ln_2(x)))


def fused_qkv_block(block: nn.Module) -> bool:
    """Whether `block` is an open_clip `ResidualAttentionBlock` whose `Attention` has one `in_proj_weight`.

    Such a block's self-attention can project queries, keys and values in one product
    (`self_attention_block`); a cross-attention block (`ln_1_kv`) cannot.
    """
    from open_clip.transformer import Attention, ResidualAttentionBlock

    return (
        type(block) is ResidualAttentionBlock
        and type(getattr(block, "attn", None)) is Attention
        and block.attn.in_proj_weight is not None
        and not hasattr(block, "ln_1_kv")
    )


def class_token_image_features(visual: nn.Module, pixel_values: torch.Tensor) -> torch.Tensor:
    """`visual(pixel_values)` of a ViT for which `reads_class_token_only`, computing less.

    Every block but the last runs on all tokens; the last one attends from the class token only (its keys
    and values are still every token's), so its query and output projections and its MLP run on one row per
    image instead of every token's (50 for ViT-B-32 at 224 px: about 7% of the tower's FLOPs). Equal to the
    full tower up to float rounding, gradients included.
    """
    x = visual._embeds(pixel_values)
    for block in visual.transformer.resblocks[:-1]:
        x = self_attention_block(block, x)
    return class_token_readout(visual, x)


def class_token_readout(visual: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """The last block of a `reads_class_token_only` ViT from the class token, pooled and projected.

    (N, L, W) tokens entering the last block -> (N, D) image features.
    """
    last = visual.transformer.resblocks[-1]
    tokens = last.ln_1(x)
    cls = x[:, :1] + last.ls_1(last.attn(tokens[:, :1], k_x=tokens, v_x=tokens))
    cls = cls + last.ls_2(last.mlp(last.ln_2(cls)))
    pooled, _ = visual._pool(cls)
    return pooled @ visual.proj if visual.proj is not None else pooled


def text_tower_reads_end_token(clip: nn.Module) -> bool:
    """Whether the text tower is causal and pooled at the end token.

    That is open_clip's native tower with "argmax" pooling: then a row's pooled feature depends only on its
    tokens up to the end token.
    """
    from open_clip.transformer import TextTransformer

    if hasattr(clip, "text"):
        tower = clip.text
        return (
            isinstance(tower, TextTransformer)
            and tower.cls_emb is None
            and tower.attn_mask is not None
            and not getattr(tower, "use_pad_mask", False)
            and getattr(tower, "pool_type", None) == "argmax"
        )
    return getattr(clip, "attn_mask", None) is not None and getattr(clip, "text_pool_type", None) == "argmax"


def encode_text_tokens(clip: nn.Module, input_ids: torch.Tensor) -> torch.Tensor:
    """Projected hidden state of every token, (N, L) ids -> (N, L, D_clip) (the "token" granularity)."""
    from open_clip.transformer import TextTransformer

    if hasattr(clip, "text"):
        tower = clip.text
        if not isinstance(tower, TextTransformer) or tower.cls_emb is not None:
            raise ValueError(
                "language_granularity='token' needs open_clip's native text transformer; this backbone's "
                f"text tower is {type(tower).__name__}"
            )
        x, attn_mask = tower._embeds(input_ids)
        x = tower.transformer(x, attn_mask=attn_mask)
        x = tower.ln_final(x)
        projection = tower.text_projection
    else:
        cast_dtype = clip.transformer.get_cast_dtype()
        length = input_ids.shape[1]
        x = clip.token_embedding(input_ids).to(cast_dtype) + clip.positional_embedding[:length].to(cast_dtype)
        mask = clip.attn_mask[:length, :length] if clip.attn_mask is not None else None
        x = clip.transformer(x, attn_mask=mask)
        x = clip.ln_final(x)
        projection = clip.text_projection
    if projection is None:
        return x
    if isinstance(projection, nn.Linear):
        return projection(x)
    return x @ projection


# =================================================================================================
# Building blocks
# =================================================================================================


#: Dropout masks on CPU come from 16-bit draws: p is rounded to a multiple of 2**-16.
_MASK_LEVELS = 1 << 16


def _cpu_keep_mask(shape: torch.Size, drop_levels: int) -> torch.Tensor:
    """Bool mask of `shape`, each element kept with probability 1 - drop_levels / 2**16.

    Four 16-bit draws per 64-bit word of numpy's PCG64, seeded by one draw of torch's default generator (so
    `torch.manual_seed` repeats the masks): faster than torch's CPU bernoulli (one mt19937 draw per element).
    """
    numel = math.prod(shape)
    seed = int(torch.randint(0, 1 << 62, (1,)).item())
    words = np.random.Generator(np.random.PCG64(seed)).bit_generator.random_raw((numel + 3) // 4)
    draws = torch.from_numpy(words.view(np.int16)[:numel]).view(shape)  # uniform over [-2**15, 2**15)
    return draws >= drop_levels - _MASK_LEVELS // 2


def dropout(x: torch.Tensor, p: float, training: bool) -> torch.Tensor:
    """`F.dropout`, with the mask drawn by `_cpu_keep_mask` on CPU (F.dropout's own elsewhere).

    On CPU the drop probability is p rounded to a multiple of 2**-16 (0.1 -> 0.100006) and kept elements are
    scaled by 1 / (1 - that), so the expectation is unchanged. Evaluation (training=False) is the identity.
    """
    if not training or p == 0.0:
        return x
    drop_levels = round(p * _MASK_LEVELS)
    if x.device.type != "cpu" or not 0 < drop_levels < _MASK_LEVELS:
        return F.dropout(x, p, training=True)
    scale = _MASK_LEVELS / (_MASK_LEVELS - drop_levels)
    return x * _cpu_keep_mask(x.shape, drop_levels).to(x.dtype).mul_(scale)  # one float mask, saved once


class LiamDropout(nn.Dropout):
    """nn.Dropout through `dropout` (its faster CPU mask); same `p`, no parameters, identity in eval mode."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return dropout(x, self.p, self.training)


#: Rows up to which `LiamLinear` on a CPU computes `W @ x^T`: a cached agent step pushes 1 to 3 rows through
#: each linear, where torch's `x @ W^T` kernel reads a weight that is not in the CPU's cache at half the
#: speed (benchmarks/small_m_linear.py, "cold" rows).
FEW_ROWS = 4


class LiamLinear(nn.Linear):
    """`nn.Linear` that computes a few rows on a CPU as `W @ x^T`, which streams the weight row by row.

    Same parameters and state dict as `nn.Linear`; outputs equal it up to float rounding (the sums run in
    another order). Training (a gradient to compute) and every other device take `nn.Linear`'s path.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        rows = x.numel() // self.in_features
        grad = torch.is_grad_enabled() and (x.requires_grad or self.weight.requires_grad)
        if x.device.type != "cpu" or grad or not 0 < rows <= FEW_ROWS:
            return super().forward(x)
        flat = x.reshape(rows, self.in_features).t()
        if self.bias is None:
            out = self.weight @ flat
        else:
            out = torch.addmm(self.bias.unsqueeze(1), self.weight, flat)
        return out.t().contiguous().view(*x.shape[:-1], self.out_features)


class LiamAdapter(nn.Module):
    """CLIP feature -> hidden: `GELU(Linear(d, h))` plus `LN(Dropout(Linear(GELU(Linear(d, 256)))))`."""

    def __init__(self, in_dim: int, config: LiamConfig) -> None:
        super().__init__()
        self.shortcut = LiamLinear(in_dim, config.hidden_size)
        self.down = LiamLinear(in_dim, config.adapter_hidden_size)
        self.up = LiamLinear(config.adapter_hidden_size, config.hidden_size)
        self.act = nn.GELU()
        self.dropout = LiamDropout(config.adapter_dropout)
        self.norm = nn.LayerNorm(config.hidden_size, eps=config.layer_norm_eps)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        branch = self.norm(self.dropout(self.up(self.act(self.down(features)))))
        return self.act(self.shortcut(features)) + branch


#: Maps per chunk of LiamMapEncoder's convolutional part: 32 maps' largest activation is 14.7 MB (32 channels
#: at 60 x 60), within a server CPU's last-level cache.
MAP_CHUNK = 32


class _GeluMaxPool(torch.autograd.Function):
    """2x2 max-pool of GELU(x) for a channels-last x (N, C, H, W); the backward runs on the picked positions.

    For the backward it keeps only what the pool picked: the pre-activations at the chosen positions and their
    indices. The backward applies GELU's derivative at those positions and scatters it (every other
    position's gradient is zero), equal to autograd through GELU then max-pool, which runs GELU's backward
    over all 4x as many positions and keeps both full-size tensors.
    """

    @staticmethod
    def forward(ctx: Any, x: torch.Tensor) -> torch.Tensor:
        n, c, h, w = x.shape
        activated = F.gelu(x.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)
        pooled, index = F.max_pool2d(activated, 2, return_indices=True)
        index = index.permute(0, 2, 3, 1).reshape(n, -1, c)  # (N, pooled H*W, C) flat positions in a plane
        ctx.save_for_backward(x.permute(0, 2, 3, 1).reshape(n, h * w, c).gather(1, index), index)
        ctx.input_shape = (n, c, h, w)
        return pooled

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx: Any, grad: torch.Tensor) -> torch.Tensor:
        picked, index = ctx.saved_tensors
        n, c, h, w = ctx.input_shape
        grad = torch.ops.aten.gelu_backward(grad.permute(0, 2, 3, 1).reshape(n, -1, c), picked)
        return picked.new_zeros(n, h * w, c).scatter_(1, index, grad).view(n, h, w, c).permute(0, 3, 1, 2)


class LiamMapEncoder(nn.Module):
    """Semantic map (C, 60, 60) -> hidden: two 3x3 convs with GELU, 2x2 max-pool, Linear + GELU.

    The convolutions run channels-last (oneDNN's fast layout for few channels; benchmarks/BENCHMARKS.md);
    GELU runs on the (N, H, W, C) view of those tensors, since torch's GELU on a channels-last tensor takes
    a path several times slower. The result equals the plain NCHW computation up to float rounding.
    """

    def __init__(self, config: LiamConfig) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(config.map_channels, 16, kernel_size=3, padding=1)
        self.conv2 = nn.Conv2d(16, 32, kernel_size=3, padding=1)
        self.pool = nn.MaxPool2d(2)
        self.proj = LiamLinear(32 * (config.map_size // 2) ** 2, config.hidden_size)
        self.act = nn.GELU()

    def _conv_act(self, conv: nn.Conv2d, x: torch.Tensor) -> torch.Tensor:
        """GELU(conv(x)) for a channels-last x, channels-last out."""
        return self.act(conv(x).permute(0, 2, 3, 1)).permute(0, 3, 1, 2)

    def _pooled(self, maps: torch.Tensor) -> torch.Tensor:
        """(n, C, 60, 60) maps -> (n, 32, 30, 30) pooled features (NCHW), the convolutional part."""
        x = maps.contiguous(memory_format=torch.channels_last)
        x = self.conv2(self._conv_act(self.conv1, x))
        if torch.is_grad_enabled() and x.requires_grad:  # training: the backward on the pooled positions
            return _GeluMaxPool.apply(x).contiguous()
        return self.pool(self.act(x.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)).contiguous()

    def forward(self, maps: torch.Tensor) -> torch.Tensor:
        """(N, C, 60, 60) maps -> (N, hidden).

        The convolutional part runs on chunks of MAP_CHUNK maps, whose activations stay in the CPU's cache
        (1.7x faster here than one pass over a whole batch); the Linear runs once on the whole batch.
        """
        pooled = [self._pooled(chunk) for chunk in maps.split(MAP_CHUNK)]
        x = pooled[0] if len(pooled) == 1 else torch.cat(pooled)
        return self.act(self.proj(x.flatten(1)))


class LiamImageActionFusion(nn.Module):
    """The pair fusion `f` of docs/design.md 1.6.

    Two frame embeddings as 2 channels of a Conv1d(2, h, 3) + LeakyReLU plus a residual Conv1d(2, h, 1),
    averaged over the feature axis: (N, D), (N, D) -> (N, h).
    """

    def __init__(self, config: LiamConfig) -> None:
        super().__init__()
        self.conv = nn.Conv1d(2, config.hidden_size, kernel_size=3, padding=1)
        self.residual = nn.Conv1d(2, config.hidden_size, kernel_size=1)
        self.act = nn.LeakyReLU()

    def forward(self, first: torch.Tensor, second: torch.Tensor) -> torch.Tensor:
        x = torch.stack([first, second], dim=1)
        return (self.act(self.conv(x)) + self.residual(x)).mean(dim=-1)


def sinusoidal_positions(positions: torch.Tensor, dim: int) -> torch.Tensor:
    """E.T.'s sinusoidal encoding at integer `positions` (..., ) -> (..., dim), scaled by 1/sqrt(dim)."""
    div_term = torch.exp(
        torch.arange(0, dim, 2, device=positions.device, dtype=torch.float32) * (-math.log(10000.0) / dim)
    )
    angles = positions.to(torch.float32).unsqueeze(-1) * div_term
    enc = torch.stack([torch.sin(angles), torch.cos(angles)], dim=-1).flatten(-2)
    return enc / math.sqrt(dim)


def liam_attention_mask(
    query_type: torch.Tensor,
    query_step: torch.Tensor,
    query_valid: torch.Tensor,
    key_type: torch.Tensor,
    key_step: torch.Tensor,
    key_valid: torch.Tensor,
    num_input_actions: int,
    query_offset: int = 0,
) -> torch.Tensor:
    """docs/design.md 1.4's attention mask for a whole batch, with tensor operations only.

    Queries (B, Nq) and keys (B, Nk) are described by modality type, step (-1 for language) and validity;
    queries are the last Nq of the keys (`query_offset` = number of cached keys before them).
    Returns a bool (B, Nq, Nk) mask, True = may attend:
    language attends to language; a frame, map or action token of step t attends to all language, frames and
    maps of steps <= t and action tokens of steps t-k..t-1 (k = num_input_actions, 0 = all). Padding keys are
    masked; a padding query attends to itself only (its output is never read), so no row is empty.
    """
    q_step = query_step.unsqueeze(-1)
    k_step = key_step.unsqueeze(-2)
    k_type = key_type.unsqueeze(-2)
    key_is_language = k_type == TOKEN_LANGUAGE
    visible_percept = ((k_type == TOKEN_FRAME) | (k_type == TOKEN_MAP)) & (k_step <= q_step)
    visible_action = (k_type == TOKEN_ACTION) & (k_step <= q_step - 1)
    if num_input_actions > 0:
        visible_action = visible_action & (k_step >= q_step - num_input_actions)
    query_is_language = (query_type == TOKEN_LANGUAGE).unsqueeze(-1)
    allowed = torch.where(
        query_is_language, key_is_language, key_is_language | visible_percept | visible_action
    )
    allowed = allowed & key_valid.unsqueeze(-2)
    n_q, n_k = query_type.shape[-1], key_type.shape[-1]
    query_index = torch.arange(n_q, device=query_type.device) + query_offset
    self_only = query_index.unsqueeze(-1) == torch.arange(n_k, device=query_type.device)
    return allowed | (self_only & ~query_valid.unsqueeze(-1))


class LiamCache:
    """Key/value cache of the fusion Transformer, with the token metadata its attention mask needs.

    Updated in place by each forward call that receives it (like transformers' DynamicCache).
    `pending_action_ids` is the action of the last cached step when it was given through `action_ids`: its
    token is appended with the next step (the action token of step t - 1 is first attended at step t).
    """

    def __init__(self, num_layers: int) -> None:
        self.key_cache: list[torch.Tensor | None] = [None] * num_layers
        self.value_cache: list[torch.Tensor | None] = [None] * num_layers
        self.token_type: torch.Tensor | None = None
        self.token_step: torch.Tensor | None = None
        self.token_valid: torch.Tensor | None = None
        self.text_length: torch.Tensor | None = None
        self.num_steps: int = 0
        self.pending_action_ids: torch.Tensor | None = None

    @property
    def batch_size(self) -> int:
        """Number of episodes in the cache (0 when empty)."""
        return 0 if self.token_type is None else self.token_type.shape[0]

    def get_seq_length(self) -> int:
        """Number of cached tokens."""
        return 0 if self.token_type is None else self.token_type.shape[1]

    def __len__(self) -> int:
        return self.get_seq_length()


def mask_bias(attention_mask: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """A boolean attention mask as an additive one: 0 where attended, -inf elsewhere (same shape)."""
    return torch.zeros(attention_mask.shape, dtype=dtype, device=attention_mask.device).masked_fill_(
        ~attention_mask, float("-inf")
    )


class LiamAttention(nn.Module):
    """Multi-head self-attention over the new tokens against cached + new keys/values."""

    def __init__(self, config: LiamConfig) -> None:
        super().__init__()
        self.num_heads = config.num_attention_heads
        self.head_dim = config.hidden_size // config.num_attention_heads
        self.q_proj = LiamLinear(config.hidden_size, config.hidden_size)
        self.k_proj = LiamLinear(config.hidden_size, config.hidden_size)
        self.v_proj = LiamLinear(config.hidden_size, config.hidden_size)
        self.out_proj = LiamLinear(config.hidden_size, config.hidden_size)
        self.dropout = config.attention_dropout

    def forward(
        self,
        hidden_states: torch.Tensor,
        attention_mask: torch.Tensor,
        past_key: torch.Tensor | None = None,
        past_value: torch.Tensor | None = None,
        eager: bool = False,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """(output, keys, values, attention weights or None).

        SDPA, or the eager softmax when `eager` (`attn_implementation="eager"`, or attention weights asked
        for).
        """
        batch, length, width = hidden_states.shape

        def heads(x: torch.Tensor) -> torch.Tensor:
            return x.view(batch, length, self.num_heads, self.head_dim).transpose(1, 2)

        query = heads(self.q_proj(hidden_states))
        key = heads(self.k_proj(hidden_states))
        value = heads(self.v_proj(hidden_states))
        if past_key is not None:
            key = torch.cat([past_key, key], dim=2)
            value = torch.cat([past_value, value], dim=2)
        drop = self.dropout if self.training else 0.0
        weights = None
        # training on CPU with attention dropout: SDPA would take its math path with torch's slower mask
        if eager or (drop > 0 and query.device.type == "cpu"):
            # scale T x d, not T x T; the mask added in place: no masked copy of the scores or of their grad
            scores = ((query / math.sqrt(self.head_dim)) @ key.transpose(-1, -2)).add_(
                mask_bias(attention_mask, query.dtype).unsqueeze(1)
            )
            probs = torch.softmax(scores.float(), dim=-1).to(query.dtype)
            weights = probs if eager else None
            out = dropout(probs, drop, self.training) @ value
        else:
            out = F.scaled_dot_product_attention(
                query, key, value, attn_mask=attention_mask.unsqueeze(1), dropout_p=drop
            )
        out = out.transpose(1, 2).reshape(batch, length, width)
        return self.out_proj(out), key, value, weights


class LiamEncoderLayer(nn.Module):
    """Post-norm Transformer encoder layer (as torch's / E.T.'s) that can run on a key/value cache."""

    def __init__(self, config: LiamConfig) -> None:
        super().__init__()
        self.self_attn = LiamAttention(config)
        self.norm1 = nn.LayerNorm(config.hidden_size, eps=config.layer_norm_eps)
        self.fc1 = LiamLinear(config.hidden_size, config.intermediate_size)
        self.fc2 = LiamLinear(config.intermediate_size, config.hidden_size)
        self.norm2 = nn.LayerNorm(config.hidden_size, eps=config.layer_norm_eps)
        self.act = ACT2FN[config.hidden_act]
        self.dropout = LiamDropout(config.dropout)
        self.dropout1 = LiamDropout(config.dropout)
        self.dropout2 = LiamDropout(config.dropout)

    def forward(
        self,
        hidden_states: torch.Tensor,
        attention_mask: torch.Tensor,
        past_key: torch.Tensor | None = None,
        past_value: torch.Tensor | None = None,
        eager: bool = False,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """(hidden states, keys, values, attention weights or None) of the new tokens."""
        attn, key, value, weights = self.self_attn(hidden_states, attention_mask, past_key, past_value, eager)
        hidden_states = self.norm1(hidden_states + self.dropout1(attn))
        ff = self.fc2(self.dropout(self.act(self.fc1(hidden_states))))
        hidden_states = self.norm2(hidden_states + self.dropout2(ff))
        return hidden_states, key, value, weights


# =================================================================================================
# Outputs
# =================================================================================================


@dataclass
class LiamActionOutput(ModelOutput):
    """Output of LiamForActionPrediction.

    Args:
        loss: `CE(actions) + w_o CE(objects) + w_p MSE(progress)` when `labels` are given.
        action_logits: (B, T, num_actions) read at the frame tokens.
        object_logits: (B, T, num_objects).
        progress: (B, T) goal progress in [0, 1].
        loss_action, loss_object, loss_progress: the unweighted parts of `loss` (means over their steps).
        loss_sums, loss_counts: each loss term ("action", "object", "progress") as a sum over its steps and
            the number of those steps, so a training loop can normalise over a larger (global) batch with
            `weighted_loss(sums, counts, config)`; `loss` is that over this batch.
        frame_hidden_states: (B, T, hidden) fusion output at the frame tokens.
        hidden_states: with `output_hidden_states`, the fusion input and each layer's output, (B, N, hidden)
            each, over the N new tokens `[language ; frames ; actions ; maps]`.
        attentions: with `output_attentions`, each layer's attention weights (B, heads, N, N_keys).
        past_key_values: the updated LiamCache when `use_cache=True`.
    """

    loss: torch.FloatTensor | None = None
    action_logits: torch.FloatTensor | None = None
    object_logits: torch.FloatTensor | None = None
    progress: torch.FloatTensor | None = None
    loss_action: torch.FloatTensor | None = None
    loss_object: torch.FloatTensor | None = None
    loss_progress: torch.FloatTensor | None = None
    loss_sums: dict[str, torch.Tensor] | None = None
    loss_counts: dict[str, torch.Tensor] | None = None
    frame_hidden_states: torch.FloatTensor | None = None
    hidden_states: tuple[torch.FloatTensor, ...] | None = None
    attentions: tuple[torch.FloatTensor, ...] | None = None
    past_key_values: LiamCache | None = None


@dataclass
class LiamContrastiveOutput(ModelOutput):
    """Output of LiamForContrastivePretraining.

    Args:
        loss: stage 1: `loss_image_action`; stage 2: `(1 - alpha) loss_text_image + alpha loss_image_action`.
        loss_image_action: mean of the two KL directions over the pairs x unique-actions matrix.
        loss_text_image: CLIP's symmetric cross-entropy over episodes (stage 2).
        i2a_accuracy: share of pairs whose most similar column is their action.
        t2i_accuracy: share of instructions whose most similar frame sequence is their own (stage 2).
        logits_per_pair: (P, U) cosine similarity / temperature, rows = pairs, columns = unique actions.
        pair_action_ids: (P,) the action of each pair. unique_action_ids: (U,) the columns.
        logits_per_text: (B, B) text x episode similarities (stage 2).
        temperature: the (clamped) image-action temperature used.
    """

    loss: torch.FloatTensor | None = None
    loss_image_action: torch.FloatTensor | None = None
    loss_text_image: torch.FloatTensor | None = None
    i2a_accuracy: torch.FloatTensor | None = None
    t2i_accuracy: torch.FloatTensor | None = None
    logits_per_pair: torch.FloatTensor | None = None
    pair_action_ids: torch.LongTensor | None = None
    unique_action_ids: torch.LongTensor | None = None
    logits_per_text: torch.FloatTensor | None = None
    temperature: torch.FloatTensor | None = None


# =================================================================================================
# Shared base
# =================================================================================================


def _shape(x: torch.Tensor | None) -> str:
    return "None" if x is None else str(tuple(x.shape))


#: Keys a processor batch or a training loop may pass that the models do not use.
_IGNORED_INPUTS = frozenset({"lengths", "num_items_in_batch"})
#: Output flags of transformers models that a model without that output accepts only when off.
_OUTPUT_FLAGS = ("output_attentions", "output_hidden_states")


def _check_extra_kwargs(kwargs: dict[str, Any]) -> None:
    """Refuse unknown inputs, and output flags this model cannot honour (instead of ignoring them)."""
    asked = [name for name in _OUTPUT_FLAGS if kwargs.get(name)]
    if asked:
        raise ValueError(
            f"{asked}: this model has no fusion Transformer, so it has no attentions or hidden states"
        )
    unknown = sorted(set(kwargs) - _IGNORED_INPUTS - set(_OUTPUT_FLAGS))
    if unknown:
        raise TypeError(f"unexpected model inputs {unknown}")


class _Language(NamedTuple):
    """The language of a forward call.

    CLIP features (B, m, D_clip) and mask (None when cached), its length per episode (B,), the index of the
    first new step and the batch size.
    """

    features: torch.Tensor | None
    mask: torch.Tensor | None
    text_length: torch.Tensor
    first_step: int
    batch: int


class _Tokens(NamedTuple):
    """The new fusion tokens (B, N, hidden) with their modality type, step and validity (B, N)."""

    hidden: torch.Tensor
    token_type: torch.Tensor
    token_step: torch.Tensor
    token_valid: torch.Tensor


class _LayerOutput(NamedTuple):
    """The last layer's output at the new tokens, the cache, and the optional per-layer outputs."""

    hidden: torch.Tensor
    cache: LiamCache | None
    hidden_states: tuple[torch.Tensor, ...] | None
    attentions: tuple[torch.Tensor, ...] | None


class LiamPreTrainedModel(PreTrainedModel):
    """Base class: the open_clip backbone, CLIP feature helpers, weight init and loading plumbing."""

    config_class = LiamConfig
    base_model_prefix = "liam"
    main_input_name = "pixel_values"
    supports_gradient_checkpointing = False
    _supports_sdpa = True
    _no_split_modules = ["LiamEncoderLayer"]  # noqa: RUF012 (transformers class attribute)

    # --- init and loading ----------------------------------------------------------------------

    def _init_weights(self, module: nn.Module) -> None:
        """LIAM's own modules.

        normal(0, initializer_range) / LayerNorm (1, 0); open_clip modules keep their own initialisation,
        except the non-persistent causal mask, rebuilt here (it is not saved).
        """
        std = self.config.initializer_range
        if getattr(module, "_liam_clip_module", False):
            mask = getattr(module, "attn_mask", None)
            if isinstance(mask, torch.Tensor) and "attn_mask" in module._buffers:
                length = mask.shape[-1]
                init.copy_(mask, torch.full((length, length), float("-inf"), device=mask.device).triu_(1))
            return
        if isinstance(module, (nn.Linear, nn.Conv1d, nn.Conv2d)):
            if isinstance(module, nn.Linear) and module is getattr(self, "action_decoder", None):
                return  # tied to the action embedding
            init.normal_(module.weight, mean=0.0, std=std)
            if module.bias is not None:
                init.zeros_(module.bias)
        elif isinstance(module, nn.Embedding):
            init.normal_(module.weight, mean=0.0, std=std)
        elif isinstance(module, nn.LayerNorm):
            init.ones_(module.weight)
            init.zeros_(module.bias)
        if isinstance(module, LiamForActionPrediction) and module.frame_placeholder is not None:
            init.normal_(module.frame_placeholder, mean=0.0, std=std)
        if isinstance(module, LiamForContrastivePretraining):
            init.constant_(module.temperature, self.config.temperature_init)

    @classmethod
    def from_pretrained(cls, *args: Any, allow_missing_weights: bool = False, **kwargs: Any) -> Any:
        """`PreTrainedModel.from_pretrained`, then open_clip's non-persistent buffers are rebuilt.

        Weights whose shapes do not fit the config (another vocabulary or size) fail, naming the vocabularies.

        Strict: a checkpoint with missing or unexpected tensors is a ValueError naming them (transformers
        would only warn and initialise the missing ones randomly), unless `allow_missing_weights=True` asks
        for exactly that.
        """
        want_info = kwargs.pop("output_loading_info", False)
        try:
            model, info = super().from_pretrained(*args, output_loading_info=True, **kwargs)
        except RuntimeError as err:
            if "mismatched_sizes" not in str(err):
                raise
            config = cls.config_class.from_pretrained(
                args[0] if args else kwargs["pretrained_model_name_or_path"]
            )
            raise ValueError(
                f"the checkpoint's weights do not fit its config ({config.num_actions} action_names, "
                f"{config.num_objects} object_names, hidden_size {config.hidden_size}): the vocabularies or "
                "sizes in config.json are not the ones the weights were trained with (shape mismatch; the "
                "load report above names the tensors)"
            ) from err
        kinds = ["missing_keys", "unexpected_keys"]
        if not kwargs.get("ignore_mismatched_sizes"):
            kinds.append("mismatched_keys")
        bad = {k: sorted(map(str, info.get(k) or ())) for k in kinds}
        if any(bad.values()) and not allow_missing_weights:
            where = args[0] if args else kwargs.get("pretrained_model_name_or_path")
            found = "; ".join(f"{len(v)} {k.replace('_', ' ')} (e.g. {v[:3]})" for k, v in bad.items() if v)
            raise ValueError(
                f"{where}: the saved weights do not match {cls.__name__}: {found}; pass "
                "allow_missing_weights=True to load anyway with those tensors random"
            )
        model._after_load()
        return (model, info) if want_info else model

    def _after_load(self) -> None:
        rebuild_open_clip_buffers(self.clip)

    @classmethod
    def from_open_clip(
        cls, name: str, pretrained: str | None = None, **config_kwargs: Any
    ) -> LiamPreTrainedModel:
        """Build from an open_clip model name with random LIAM weights.

        `pretrained`: None (random CLIP weights, nothing downloaded), an open_clip tag (downloaded) or a local
        checkpoint file (safetensors or a plain tensor checkpoint). Other keyword arguments go to LiamConfig.
        """
        clip_model_config = config_kwargs.pop("clip_model_config", None)
        if clip_model_config is None:
            clip_model_config = lookup_open_clip_config(name)
        clip_model_config = copy.deepcopy(clip_model_config)
        state_dict, source, preprocess = None, None, None
        if pretrained is not None:
            source, extra = resolve_open_clip_pretrained(name, pretrained)
            if "quick_gelu" in extra:
                clip_model_config["quick_gelu"] = bool(extra.pop("quick_gelu"))
            preprocess = extra or None
            state_dict = load_open_clip_state_dict(source)
        config = LiamConfig(
            clip_model_name=name,
            clip_model_config=clip_model_config,
            clip_pretrained=pretrained,
            clip_preprocess_cfg=config_kwargs.pop("clip_preprocess_cfg", preprocess),
            **config_kwargs,
        )
        model = cls(config)
        if state_dict is not None:
            load_clip_weights(model.clip, state_dict, source=source, name=name)
        return model

    # --- CLIP features -------------------------------------------------------------------------

    @property
    def _clip_frozen(self) -> bool:
        return False

    def _check_ids(self, input_ids: torch.Tensor, name: str, ndim: int) -> None:
        length = self.config.context_length
        if input_ids.ndim != ndim or input_ids.shape[-1] != length:
            expected = f"(N, {length})" if ndim == 2 else f"(B, L, {length})"
            raise ValueError(f"{name} must have shape {expected}; got {_shape(input_ids)}")

    def get_text_features(self, input_ids: torch.Tensor) -> torch.Tensor:
        """Pooled, projected CLIP text features: (N, 77) token ids -> (N, D_clip)."""
        self._check_ids(input_ids, "input_ids", 2)
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self._clip_frozen):
            return self.clip.encode_text(input_ids)

    def get_text_features_trimmed(self, input_ids: torch.Tensor) -> torch.Tensor:
        """`get_text_features` with the batch cut to its longest row first: (N, 77) -> (N, D_clip).

        Equal to `get_text_features` (a causal tower read at the end token never looks past it) at a
        fraction of the cost for short rows such as single words; other towers run at full length.
        """
        self._check_ids(input_ids, "input_ids", 2)
        if not text_tower_reads_end_token(self.clip):
            return self.get_text_features(input_ids)
        positions = torch.arange(input_ids.shape[1], device=input_ids.device)
        length = int(torch.where(input_ids != 0, positions, -1).amax().item()) + 1 if input_ids.numel() else 0
        cut = input_ids[:, : max(length, 1)]
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self._clip_frozen):
            tokens = encode_text_tokens(self.clip, cut)
        return tokens[torch.arange(cut.shape[0], device=cut.device), cut.argmax(dim=-1)]

    def get_text_token_features(self, input_ids: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Projected CLIP hidden state of every token: (N, 77) -> ((N, 77, D_clip), valid (N, 77) bool).

        A token is valid up to the last non-zero id of its row (open_clip pads with id 0).
        """
        self._check_ids(input_ids, "input_ids", 2)
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self._clip_frozen):
            features = encode_text_tokens(self.clip, input_ids)
        positions = torch.arange(input_ids.shape[1], device=input_ids.device)
        last = torch.where(input_ids != 0, positions, -1).amax(dim=1, keepdim=True)
        return features, positions <= last

    def check_pixel_values(self, pixel_values: torch.Tensor) -> None:
        """Raise a ValueError unless `pixel_values` is (N, 3, S, S) at this model's image size S."""
        size = self.config.image_size
        if pixel_values.ndim != 4 or tuple(pixel_values.shape[1:]) != (3, size, size):
            raise ValueError(
                f"pixel_values must have shape (N, 3, {size}, {size}); got {_shape(pixel_values)}"
            )

    def get_image_features(self, pixel_values: torch.Tensor) -> torch.Tensor:
        """Pooled, projected CLIP image features: (N, 3, S, S) CLIP-normalised pixels -> (N, D_clip)."""
        self.check_pixel_values(pixel_values)
        pixel_values = pixel_values.to(self.dtype)  # inputs follow the model's dtype (bf16 models, ...)
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self._clip_frozen):
            visual = getattr(self.clip, "visual", None)
            if visual is not None and reads_class_token_only(visual):
                return class_token_image_features(visual, pixel_values)
            return _pooled_image(self.clip.encode_image(pixel_values))

    def encode_frames(
        self, pixel_values: torch.Tensor, step_mask: torch.Tensor | None = None
    ) -> torch.Tensor:
        """CLIP features of an episode batch.

        (B, T, 3, S, S) -> (B, T, D_clip); padded steps give zeros (and are not encoded).
        """
        size = self.config.image_size
        if pixel_values.ndim != 5 or tuple(pixel_values.shape[2:]) != (3, size, size):
            raise ValueError(
                f"pixel_values must have shape (B, T, 3, {size}, {size}); got {_shape(pixel_values)}"
            )
        batch, steps = pixel_values.shape[:2]
        valid = (
            torch.ones(batch, steps, dtype=torch.bool, device=pixel_values.device)
            if step_mask is None
            else step_mask.bool()
        )
        out = pixel_values.new_zeros(batch, steps, self.config.clip_embed_dim)
        if valid.any():
            features = self.get_image_features(pixel_values[valid])
            out = out.to(features.dtype)
            out[valid] = features
        return out

    def encode_language(
        self,
        input_ids: torch.Tensor,
        text_attention_mask: torch.Tensor | None = None,
        granularity: str | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Language features at the configured granularity, as forward takes them precomputed.

        (B, L, 77) ids (all-zero rows, or rows where the optional (B, L) `text_attention_mask` is 0, are
        padding) -> (text_embeds (B, m, D_clip), text_attention_mask (B, m)), real entries first:
        word / sentence: one pooled embedding per row; token: every token of every row.
        """
        self._check_ids(input_ids, "input_ids", 3)
        granularity = granularity or self.config.language_granularity
        batch, rows, length = input_ids.shape
        row_valid = (input_ids != 0).any(dim=-1)
        if text_attention_mask is not None:
            if tuple(text_attention_mask.shape) != (batch, rows):
                raise ValueError(
                    f"text_attention_mask must have shape (B, L) = {(batch, rows)} with input_ids; got "
                    f"{_shape(text_attention_mask)}"
                )
            row_valid = row_valid & text_attention_mask.to(row_valid.device).bool()
        dim = self.config.clip_embed_dim
        if granularity == "token":
            features = input_ids.new_zeros((batch, rows, length, dim), dtype=torch.float32)
            token_valid = torch.zeros(batch, rows, length, dtype=torch.bool, device=input_ids.device)
            if row_valid.any():
                feats, valid = self.get_text_token_features(input_ids[row_valid])
                features = features.to(feats.dtype)
                features[row_valid] = feats
                token_valid[row_valid] = valid
            return _compact(
                features.reshape(batch, rows * length, dim), token_valid.reshape(batch, rows * length)
            )
        features = input_ids.new_zeros((batch, rows, dim), dtype=torch.float32)
        if row_valid.any():
            feats = self.get_text_features(input_ids[row_valid])
            features = features.to(feats.dtype)
            features[row_valid] = feats
        return _compact(features, row_valid)

    def clip_fingerprint(self, processor: Any | None = None) -> str:
        """The key of the feature cache: sha256 over what the CLIP features depend on.

        The CLIP weights, the open_clip config and, given the processor that feeds the model, its
        preprocessing settings (the processor owns them).
        """
        digest = hashlib.sha256()
        meta: dict[str, Any] = {"clip_model_config": self.config.clip_model_config}
        if processor is not None:
            meta["preprocessing"] = processor.preprocessing_settings()
        digest.update(json.dumps(meta, sort_keys=True, default=str).encode())
        for key, tensor in sorted(self.clip.state_dict().items()):
            tensor = tensor.detach().to("cpu").contiguous()
            digest.update(f"{key}:{tensor.dtype}:{tuple(tensor.shape)}".encode())
            digest.update(tensor.reshape(-1).view(torch.uint8).numpy())  # the buffer itself, no copy
        return digest.hexdigest()


def _compact(features: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Move the valid entries of each row to the front (stable), drop all-padding columns at the end."""
    order = torch.sort((~mask).to(torch.int8), dim=1, stable=True).indices
    mask = torch.gather(mask, 1, order)
    features = torch.gather(features, 1, order.unsqueeze(-1).expand(-1, -1, features.shape[-1]))
    width = int(mask.sum(dim=1).max().item()) if mask.numel() else 0
    return features[:, :width], mask[:, :width]


# =================================================================================================
# Step-by-step inference (batched over episodes, on the key/value cache)
# =================================================================================================


@contextlib.contextmanager
def eval_mode(module: nn.Module) -> Iterator[None]:
    """Run `module` in eval mode and give every submodule back its own train / eval flag afterwards.

    So a step-by-step caller never depends on, or changes, the mode its caller left the model in. Only the
    submodules in training mode are switched and switched back: a model already in eval mode (an agent's,
    at every step) costs one walk over its modules, not two assignments to each (2 ms for ViT-B-32).
    """
    training = [m for m in module.modules() if m.training]
    for m in training:  # what module.eval() does, without the cost of its recursive calls
        m.training = False
    try:
        yield
    finally:
        for m in training:
            m.training = True


@dataclass
class LiamStepOutput(ModelOutput):
    """One lockstep step of a batch of episodes (B = episodes in the batch).

    Args:
        action_ids: (B,) the chosen action of each episode among the real actions (never `<<pad>>`):
            greedy (argmax) or sampled at `temperature`.
        object_ids: (B,) the argmax object class.
        action_logits: (B, num_actions) logits, equal to the full forward pass's at this step.
        object_logits: (B, num_objects).
        progress: (B,) goal progress in [0, 1].
    """

    action_ids: torch.LongTensor | None = None
    object_ids: torch.LongTensor | None = None
    action_logits: torch.FloatTensor | None = None
    object_logits: torch.FloatTensor | None = None
    progress: torch.FloatTensor | None = None


class LiamEpisodes:
    """A batch of episodes run in lockstep by `start_episode` / `step`.

    The key/value cache (language encoded once, then the tokens of each step appended), the step count and
    each episode's last action. `keep(index)` drops finished episodes so later steps cost nothing for them.
    """

    def __init__(self, cache: LiamCache, max_positions: int) -> None:
        self.cache = cache
        self.max_positions = max_positions
        self.last_action_ids: torch.Tensor | None = None

    @property
    def batch_size(self) -> int:
        """Number of episodes in the batch."""
        return self.cache.batch_size

    @property
    def num_steps(self) -> int:
        """Steps taken by every episode of the batch so far."""
        return self.cache.num_steps

    def steps_left(self) -> torch.Tensor:
        """(B,) steps each episode can still take before language + steps exceed max_position_embeddings."""
        return self.max_positions - self.cache.text_length - self.cache.num_steps

    def keep(self, index: torch.Tensor | list[int]) -> None:
        """Keep only the episodes at `index` (positions in the current batch, in the new order)."""
        cache = self.cache
        index = torch.as_tensor(index, dtype=torch.long, device=cache.text_length.device)
        if index.ndim != 1 or (
            index.numel() and not 0 <= int(index.min()) <= int(index.max()) < self.batch_size
        ):
            raise ValueError(f"keep() needs positions in [0, {self.batch_size}); got {index.tolist()}")

        def rows(x: torch.Tensor | None) -> torch.Tensor | None:
            return None if x is None else x.index_select(0, index.to(x.device))

        cache.key_cache = [rows(k) for k in cache.key_cache]
        cache.value_cache = [rows(v) for v in cache.value_cache]
        cache.token_type, cache.token_step = rows(cache.token_type), rows(cache.token_step)
        cache.token_valid, cache.text_length = rows(cache.token_valid), rows(cache.text_length)
        cache.pending_action_ids = rows(cache.pending_action_ids)
        self.last_action_ids = rows(self.last_action_ids)


class LiamSteppingMixin:
    """`start_episode` / `step`.

    The step-by-step policy shipped with the model (remote code), batched over episodes. Runs in eval mode
    without changing the caller's train / eval mode, without gradients, with the inputs cast to the model's
    dtype.
    """

    @torch.no_grad()
    def start_episode(
        self,
        input_ids: torch.LongTensor | None = None,
        text_attention_mask: torch.Tensor | None = None,
        text_embeds: torch.FloatTensor | None = None,
    ) -> LiamEpisodes:
        """Encode the instructions of B episodes once.

        input_ids (B, L, 77) as the processor gives them for `instructions=[...]` (or text_embeds (B, m,
        D_clip) with text_attention_mask).
        """
        if text_embeds is not None:
            text_embeds = text_embeds.to(self.dtype)
        with eval_mode(self):
            out = self(
                input_ids=input_ids,
                text_attention_mask=text_attention_mask,
                text_embeds=text_embeds,
                use_cache=True,
            )
        return LiamEpisodes(out.past_key_values, self.config.max_position_embeddings)

    def _previous_actions(
        self, episodes: LiamEpisodes, previous_action_ids: torch.Tensor | None, device: torch.device
    ) -> torch.Tensor:
        """(B,) the action token of a_{t-1} for the new step.

        Pad at step 0, the given ids (checked), or the episodes' own last chosen actions.
        """
        pad = self.config.pad_action_id
        batch, t = episodes.batch_size, episodes.num_steps
        if t == 0:
            if previous_action_ids is not None:
                raise ValueError("previous_action_ids was given at step 0, where there is no previous action")
            return torch.full((batch,), pad, dtype=torch.long, device=device)
        if previous_action_ids is None:
            return episodes.last_action_ids
        previous = torch.as_tensor(previous_action_ids, dtype=torch.long).to(device)
        if tuple(previous.shape) != (batch,):
            raise ValueError(f"previous_action_ids must have shape ({batch},); got {tuple(previous.shape)}")
        if bool(((previous < 0) | (previous >= pad)).any()):
            raise ValueError(
                f"previous_action_ids of step {t} must be real action ids in [0, {pad}); got "
                f"{previous.tolist()}"
            )
        return previous

    @torch.no_grad()
    def step(
        self,
        episodes: LiamEpisodes,
        pixel_values: torch.FloatTensor | None = None,
        image_embeds: torch.FloatTensor | None = None,
        maps: torch.FloatTensor | None = None,
        previous_action_ids: torch.LongTensor | None = None,
        do_sample: bool = False,
        temperature: float = 1.0,
        generator: torch.Generator | None = None,
    ) -> LiamStepOutput:
        """Advance every episode of the batch by one step and choose its action.

        Args:
            episodes: from `start_episode` (updated in place).
            pixel_values: (B, 3, S, S) the current CLIP-normalised frames; neither this nor image_embeds
                when use_images=False.
            image_embeds: (B, D_clip) the current frames' CLIP embeddings, instead of pixel_values.
            maps: (B, C, 60, 60) the current semantic maps (use_map=True).
            previous_action_ids: (B,) a_{t-1} to feed (teacher forcing); None feeds each episode's own last
                chosen action. Must be None at step 0.
            do_sample: sample the action from softmax(logits / temperature) over the real actions instead of
                taking the argmax.
            temperature: the softmax temperature when sampling (> 0).
            generator: the random generator that sampling draws from (None: torch's default).
        """
        config = self.config
        device = self.token_type_embeddings.weight.device
        batch, t = episodes.batch_size, episodes.num_steps
        if do_sample and not temperature > 0:
            raise ValueError(f"temperature must be > 0 to sample; got {temperature}")
        previous = self._previous_actions(episodes, previous_action_ids, device)
        if bool((episodes.steps_left() < 1).any()):
            raise ValueError(
                f"step {t} exceeds max_position_embeddings={config.max_position_embeddings} for some episode "
                "(language + steps); end those episodes or keep() the others"
            )

        def one_step(x: torch.Tensor | None, name: str, ndim: int) -> torch.Tensor | None:
            if x is None:
                return None
            if x.ndim != ndim or x.shape[0] != batch:
                raise ValueError(
                    f"{name} of step {t} must have {ndim} dims with batch {batch} first; got {_shape(x)}"
                )
            return x.to(device=device, dtype=self.dtype).unsqueeze(1)

        with eval_mode(self):
            out = self(
                pixel_values=one_step(pixel_values, "pixel_values", 4),
                image_embeds=one_step(image_embeds, "image_embeds", 2),
                maps=one_step(maps, "maps", 4),
                previous_action_ids=previous.unsqueeze(1),
                past_key_values=episodes.cache,
            )
        action_logits = out.action_logits[:, -1].float()
        real = action_logits[:, : config.pad_action_id]
        if do_sample:
            probs = torch.softmax(real / temperature, dim=-1)
            chosen = torch.multinomial(probs.cpu(), 1, generator=generator).squeeze(1).to(device)
        else:
            chosen = real.argmax(dim=-1)
        episodes.last_action_ids = chosen
        object_logits = out.object_logits[:, -1].float()
        return LiamStepOutput(
            action_ids=chosen,
            object_ids=object_logits.argmax(dim=-1),
            action_logits=action_logits,
            object_logits=object_logits,
            progress=out.progress[:, -1].float(),
        )


# =================================================================================================
# Action prediction
# =================================================================================================


class LiamForActionPrediction(LiamSteppingMixin, LiamPreTrainedModel):
    """LIAM (docs/design.md 1.1-1.5).

    Language, frames, previous actions and semantic maps fused by a Transformer encoder; action, object and
    goal-progress heads read at the frame tokens. Runs on a key/value cache (`use_cache` / `past_key_values`)
    for step-by-step agents.
    """

    _tied_weights_keys = {"action_decoder.weight": "action_embeddings.weight"}  # noqa: RUF012

    def __init__(self, config: LiamConfig) -> None:
        super().__init__(config)
        h, d = config.hidden_size, config.clip_embed_dim
        if h % 2:
            raise ValueError(f"hidden_size must be even for the sinusoidal positions; got {h}")
        self.clip = build_open_clip_model(config.clip_model_config)
        self.language_adapter = LiamAdapter(d, config)
        self.frame_adapter = LiamAdapter(d, config)
        # use_images=False: one learned frame feature (CLIP space) stands in for every frame
        self.frame_placeholder = nn.Parameter(torch.zeros(d)) if not config.use_images else None
        self.action_embeddings = nn.Embedding(config.num_actions, h)
        self.map_encoder = LiamMapEncoder(config) if config.use_map else None
        self.token_type_embeddings = nn.Embedding(4, h)
        self.embed_norm = nn.LayerNorm(h, eps=config.layer_norm_eps)
        self.embed_dropout = LiamDropout(config.dropout)
        self.layers = nn.ModuleList([LiamEncoderLayer(config) for _ in range(config.num_hidden_layers)])
        self.action_head = LiamLinear(h, h)
        self.action_decoder = LiamLinear(h, config.num_actions, bias=False)
        self.object_skip = LiamLinear(d, h)
        self.object_head = LiamLinear(h, config.num_objects)
        self.progress_head = LiamLinear(h, 1)
        self.post_init()
        self._apply_freeze()

    # --- plumbing --------------------------------------------------------------------------------

    @property
    def _clip_frozen(self) -> bool:
        return bool(self.config.freeze_clip)

    def _apply_freeze(self) -> None:
        if self.config.freeze_clip:
            self.clip.requires_grad_(False)
            self.clip.eval()

    def _after_load(self) -> None:
        super()._after_load()
        self._apply_freeze()

    def train(self, mode: bool = True) -> LiamForActionPrediction:
        """As nn.Module.train, but a frozen CLIP stays in eval mode (batch-norm statistics, dropout)."""
        super().train(mode)
        if self.config.freeze_clip:
            self.clip.eval()
        return self

    def get_input_embeddings(self) -> nn.Module:
        """The action embedding (the model's input vocabulary)."""
        return self.action_embeddings

    def set_input_embeddings(self, value: nn.Module) -> None:
        """Replace the action embedding."""
        self.action_embeddings = value

    def get_output_embeddings(self) -> nn.Module:
        """The action decoder, tied to the action embedding."""
        return self.action_decoder

    @classmethod
    def from_pretraining(
        cls, path_or_model: str | os.PathLike | LiamForContrastivePretraining, **config_kwargs: Any
    ) -> LiamForActionPrediction:
        """Initialise from a pre-training model (or its saved folder).

        Its CLIP weights and action embedding; everything else random. Keyword arguments override the
        configuration (not the CLIP architecture).
        """
        source = path_or_model
        if not isinstance(source, LiamForContrastivePretraining):
            source = LiamForContrastivePretraining.from_pretrained(path_or_model)
        for key in ("clip_model_config", "clip_model_name"):
            if key in config_kwargs:
                raise ValueError(f"{key} comes from the pre-training model and cannot be overridden")
        values = source.config.to_dict()
        for key in ("architectures", "auto_map", "transformers_version", "model_type", "_name_or_path"):
            values.pop(key, None)
        values.update(config_kwargs)
        config = LiamConfig(**values)
        emb = source.action_embeddings.weight
        if tuple(emb.shape) != (config.num_actions, config.hidden_size):
            raise ValueError(
                f"the pre-training action embedding has shape {tuple(emb.shape)}; this configuration needs "
                f"({config.num_actions}, {config.hidden_size}) (num_actions, hidden_size)"
            )
        model = cls(config)
        model.clip.load_state_dict(source.clip.state_dict())
        with torch.no_grad():
            model.action_embeddings.weight.copy_(emb)
        model.tie_weights()
        model._apply_freeze()
        return model

    # --- input checks ------------------------------------------------------------------------------

    def _num_steps(self, inputs: dict[str, torch.Tensor | None]) -> tuple[int, int]:
        """Batch size and number of (new) steps, checking that every step input agrees."""
        expected_ndim = {
            "pixel_values": 5,
            "image_embeds": 3,
            "action_ids": 2,
            "previous_action_ids": 2,
            "maps": 5,
            "step_mask": 2,
            "labels": 2,
            "object_labels": 2,
        }
        shapes = {}
        for name, value in inputs.items():
            if value is None:
                continue
            if value.ndim != expected_ndim[name] or value.ndim < 2:
                raise ValueError(
                    f"{name} must be {expected_ndim[name]}-D with (B, T) first; got {_shape(value)}"
                )
            shapes[name] = tuple(value.shape[:2])
        if not shapes:
            return -1, -1
        if len(set(shapes.values())) > 1:
            detail = ", ".join(f"{k} (B, T) = {v}" for k, v in shapes.items())
            raise ValueError(f"step inputs disagree on batch size B or number of steps T: {detail}")
        return next(iter(shapes.values()))

    def _check_step_inputs(
        self,
        pixel_values: torch.Tensor | None,
        image_embeds: torch.Tensor | None,
        maps: torch.Tensor | None,
    ) -> None:
        config = self.config
        if pixel_values is not None and image_embeds is not None:
            raise ValueError("pass either pixel_values or image_embeds, not both")
        if not config.use_images and (pixel_values is not None or image_embeds is not None):
            raise ValueError("this model has use_images=False (one learned frame vector); do not pass frames")
        if image_embeds is not None and image_embeds.shape[-1] != config.clip_embed_dim:
            raise ValueError(
                f"image_embeds must have shape (B, T, {config.clip_embed_dim}); got {_shape(image_embeds)}"
            )
        if pixel_values is not None:
            size = config.image_size
            if tuple(pixel_values.shape[2:]) != (3, size, size):
                raise ValueError(
                    f"pixel_values must have shape (B, T, 3, {size}, {size}); got {_shape(pixel_values)}"
                )
        if maps is not None:
            if not config.use_map:
                raise ValueError("maps were given but this model has use_map=False")
            expected = (config.map_channels, config.map_size, config.map_size)
            if tuple(maps.shape[2:]) != expected:
                raise ValueError(
                    f"maps must have shape (B, T, {expected[0]}, {expected[1]}, {expected[2]}) "
                    f"(map_channels={config.map_channels}); got {_shape(maps)}"
                )

    # --- forward -------------------------------------------------------------------------------------

    def forward(
        self,
        input_ids: torch.LongTensor | None = None,
        text_embeds: torch.FloatTensor | None = None,
        text_attention_mask: torch.Tensor | None = None,
        pixel_values: torch.FloatTensor | None = None,
        image_embeds: torch.FloatTensor | None = None,
        action_ids: torch.LongTensor | None = None,
        maps: torch.FloatTensor | None = None,
        step_mask: torch.Tensor | None = None,
        labels: torch.LongTensor | None = None,
        object_labels: torch.LongTensor | None = None,
        previous_action_ids: torch.LongTensor | None = None,
        use_cache: bool | None = None,
        past_key_values: LiamCache | None = None,
        output_attentions: bool | None = None,
        output_hidden_states: bool | None = None,
        return_dict: bool | None = None,
        **kwargs: Any,
    ) -> LiamActionOutput | tuple:
        r"""Predict actions, objects and progress at every step.

        Args: input_ids: (B, L, 77) CLIP token ids, one text unit per row (word / sentence granularity) or
            chunks of the joined instruction (token granularity); all-zero rows are padding. text_embeds: (B,
            m, D_clip) precomputed language features (see `encode_language`), with text_attention_mask (B, m),
            1 = real. pixel_values: (B, T, 3, S, S) CLIP-normalised frames, or image_embeds (B, T, D_clip).
            action_ids: (B, T) a_0..a_{T-1} (padded with config.pad_action_id); step t attends to the action
            tokens of a_{t-k}..a_{t-1}. The token of a_{T-1} influences no output at steps <= T-1; with
            `use_cache` it is kept pending in the cache and appended with the next step. maps: (B, T, C, 60,
            60) semantic maps (use_map=True). step_mask: (B, T) 1 = real step (None = all real). labels,
            object_labels: (B, T) targets, IGNORE_INDEX (-100) and pad ignored. previous_action_ids: cached
            stepping: (B, T) a_{t-1} for each new step t, instead of action_ids (the entry of step 0 is
            ignored). Teacher forcing or the agent's own previous prediction. use_cache: return the key/value
            cache (`past_key_values`) to continue step by step. past_key_values: a LiamCache from an earlier
            call: the inputs are then the next steps only (no language inputs); outputs equal those of the
            full forward pass. output_attentions: also return each layer's attention weights (B, heads, N_new,
            N_keys); they are computed with the eager attention for that call (SDPA does not return them).
            output_hidden_states: also return the fusion input and each layer's output (B, N_new, hidden).
        """
        _check_extra_kwargs(kwargs)
        return_dict = True if return_dict is None else return_dict
        cache = past_key_values
        use_cache = bool(use_cache) or cache is not None
        batch, steps = self._check_inputs(
            input_ids, text_embeds, cache, action_ids, previous_action_ids, pixel_values, image_embeds, maps,
            {"step_mask": step_mask, "labels": labels, "object_labels": object_labels},
        )  # fmt: skip
        language = self._embed_language(input_ids, text_embeds, text_attention_mask, cache, batch)
        batch, steps = (language.batch, 0) if batch < 0 else (batch, steps)
        valid = self._step_validity(step_mask, batch, steps, use_cache)
        frame_features = self._frame_features(pixel_values, image_embeds, maps, valid, batch, steps)
        prev_actions, pending = self._previous_actions_of_steps(
            action_ids, previous_action_ids, cache, batch, steps
        )
        tokens = self._step_tokens(language, frame_features, prev_actions, maps, valid, cache)
        layers = self._run_layers(
            tokens, cache, use_cache, bool(output_attentions), bool(output_hidden_states)
        )
        if layers.cache is not None:  # what the next step on the cache needs
            layers.cache.text_length, layers.cache.pending_action_ids = language.text_length, pending
            layers.cache.num_steps = language.first_step + steps
        frame_start = language.features.shape[1] if cache is None else 0
        frame_hidden = layers.hidden[:, frame_start : frame_start + steps]
        action_logits, object_logits, progress = self._heads(frame_hidden, frame_features)
        losses = {}  # progress has a target only over whole episodes (not on a cache)
        if labels is not None:
            full = progress if cache is None else None
            terms = self.loss_terms(action_logits, object_logits, full, labels, object_labels, valid)
            losses = self._loss_output(*terms)
        output = LiamActionOutput(
            action_logits=action_logits,
            object_logits=object_logits,
            progress=progress,
            **losses,
            frame_hidden_states=frame_hidden,
            hidden_states=layers.hidden_states,
            attentions=layers.attentions,
            past_key_values=layers.cache,
        )
        return output if return_dict else output.to_tuple()

    # --- the steps of forward ----------------------------------------------------------------------

    def _check_inputs(
        self,
        input_ids: torch.Tensor | None,
        text_embeds: torch.Tensor | None,
        cache: LiamCache | None,
        action_ids: torch.Tensor | None,
        previous_action_ids: torch.Tensor | None,
        pixel_values: torch.Tensor | None,
        image_embeds: torch.Tensor | None,
        maps: torch.Tensor | None,
        per_step: dict[str, torch.Tensor | None],
    ) -> tuple[int, int]:
        """Refuse conflicting inputs; the batch size and number of new steps ((-1, -1) without steps)."""
        if input_ids is not None and text_embeds is not None:
            raise ValueError("pass either input_ids or text_embeds, not both")
        if cache is not None and (input_ids is not None or text_embeds is not None):
            raise ValueError("past_key_values already holds the language; pass only the new steps")
        if action_ids is not None and previous_action_ids is not None:
            raise ValueError("pass either action_ids or previous_action_ids, not both")
        self._check_step_inputs(pixel_values, image_embeds, maps)
        batch, steps = self._num_steps(
            {
                "pixel_values": pixel_values,
                "image_embeds": image_embeds,
                "action_ids": action_ids,
                "previous_action_ids": previous_action_ids,
                "maps": maps,
                **per_step,
            }
        )
        if cache is not None:
            if batch < 0:
                raise ValueError("past_key_values was given without any new step inputs")
            if cache.batch_size != batch:
                raise ValueError(
                    f"past_key_values holds batch size {cache.batch_size}; the new steps have {batch}"
                )
        return batch, steps

    def _embed_language(
        self,
        input_ids: torch.Tensor | None,
        text_embeds: torch.Tensor | None,
        text_attention_mask: torch.Tensor | None,
        cache: LiamCache | None,
        batch: int,
    ) -> _Language:
        """CLIP features of the language (none when it is cached), its length and the first new step."""
        config, device = self.config, self.token_type_embeddings.weight.device
        if cache is not None:
            return _Language(None, None, cache.text_length, cache.num_steps, batch)
        features = mask = None
        if not config.use_language:  # the actions-only ablation: language inputs take no part
            input_ids = text_embeds = text_attention_mask = None
        if input_ids is not None:
            features, mask = self.encode_language(input_ids, text_attention_mask)
        elif text_embeds is not None:
            if text_embeds.ndim != 3 or text_embeds.shape[-1] != config.clip_embed_dim:
                raise ValueError(
                    f"text_embeds must have shape (B, m, {config.clip_embed_dim}); got {_shape(text_embeds)}"
                )
            if text_attention_mask is None or tuple(text_attention_mask.shape) != tuple(
                text_embeds.shape[:2]
            ):
                raise ValueError(
                    f"text_attention_mask must have shape (B, m) = {tuple(text_embeds.shape[:2])} with "
                    f"text_embeds; got {_shape(text_attention_mask)}"
                )
            features, mask = _compact(text_embeds, text_attention_mask.bool())
        lang_batch = features.shape[0] if features is not None else -1
        if batch < 0 and lang_batch < 0:
            raise ValueError("no inputs: pass input_ids / text_embeds and the steps of an episode")
        if batch >= 0 and lang_batch >= 0 and lang_batch != batch:
            raise ValueError(f"language inputs have batch size {lang_batch} but the step inputs have {batch}")
        batch = lang_batch if batch < 0 else batch
        if features is None:
            features = torch.zeros(batch, 0, config.clip_embed_dim, device=device)
            mask = torch.zeros(batch, 0, dtype=torch.bool, device=device)
        return _Language(features, mask, mask.sum(dim=1), 0, batch)

    def _step_validity(
        self, step_mask: torch.Tensor | None, batch: int, steps: int, use_cache: bool
    ) -> torch.Tensor:
        """(B, T) bool, True = real step; real steps first, and all real on a cache."""
        device = self.token_type_embeddings.weight.device
        if step_mask is None:
            valid = torch.ones(batch, steps, dtype=torch.bool, device=device)
        else:
            valid = step_mask.to(device=device, dtype=torch.bool)
        if use_cache and not bool(valid.all()):
            raise ValueError(
                "use_cache needs every step real (step_mask all ones); run padded batches without it"
            )
        if bool((valid[:, 1:] & ~valid[:, :-1]).any()):
            raise ValueError("step_mask must mark real steps first, then padding")
        return valid

    def _frame_features(
        self,
        pixel_values: torch.Tensor | None,
        image_embeds: torch.Tensor | None,
        maps: torch.Tensor | None,
        valid: torch.Tensor,
        batch: int,
        steps: int,
    ) -> torch.Tensor:
        """(B, T, D_clip) frame features: encoded pixels, given embeddings, or the learned placeholder."""
        config, device = self.config, self.token_type_embeddings.weight.device
        if steps == 0:
            return torch.zeros(batch, 0, config.clip_embed_dim, device=device)
        if config.use_map and maps is None:
            raise ValueError(
                f"maps (B, T, {config.map_channels}, {config.map_size}, {config.map_size}) are required "
                "(use_map=True)"
            )
        if not config.use_images:
            return self.frame_placeholder.expand(batch, steps, -1)
        if image_embeds is not None:
            return image_embeds.to(device)
        if pixel_values is not None:
            return self.encode_frames(pixel_values, valid)
        raise ValueError(
            "pixel_values (B, T, 3, S, S) or image_embeds (B, T, D_clip) are required (use_images=True)"
        )

    def _previous_actions_of_steps(
        self,
        action_ids: torch.Tensor | None,
        previous_action_ids: torch.Tensor | None,
        cache: LiamCache | None,
        batch: int,
        steps: int,
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(B, T) the action a_{t-1} of every new step t (pad where there is none).

        Also the action of the last step when it was given (kept pending in the cache for the next step).
        """
        device, pad = self.token_type_embeddings.weight.device, self.config.pad_action_id
        first_step = cache.num_steps if cache is not None else 0
        pending = cache.pending_action_ids if cache is not None else None
        if previous_action_ids is not None:
            return previous_action_ids.to(device), None
        if action_ids is not None:
            action_ids = action_ids.to(device)
            if first_step > 0 and pending is None:
                raise ValueError(
                    f"the cache has no action for step {first_step - 1}; pass previous_action_ids for the "
                    "new steps"
                )
            first = (
                pending if pending is not None else torch.full((batch,), pad, dtype=torch.long, device=device)
            )
            return torch.cat([first.unsqueeze(1), action_ids[:, :-1]], dim=1), action_ids[:, -1]
        if steps == 0:
            return torch.zeros(batch, 0, dtype=torch.long, device=device), None
        if pending is not None and steps == 1:
            return pending.unsqueeze(1), None
        if first_step == 0 and steps == 1:
            return torch.full((batch, 1), pad, dtype=torch.long, device=device), None
        raise ValueError(
            f"action_ids (B, T) are required for {steps} step(s) starting at step {first_step} (or "
            "previous_action_ids when stepping on a cache)"
        )

    def _step_tokens(
        self,
        language: _Language,
        frame_features: torch.Tensor,
        prev_actions: torch.Tensor,
        maps: torch.Tensor | None,
        valid: torch.Tensor,
        cache: LiamCache | None,
    ) -> _Tokens:
        """The new tokens `[language ; frames ; actions ; maps]` (docs/design.md 1.3).

        Embeddings plus modality type and sinusoidal position, normalised, with the metadata of the attention
        rule.
        """
        config, device = self.config, self.token_type_embeddings.weight.device
        dtype = self.token_type_embeddings.weight.dtype
        batch, steps = valid.shape
        t0 = language.first_step
        if (
            int(language.text_length.max().item() if batch else 0) + t0 + steps
            > config.max_position_embeddings
        ):
            raise ValueError(
                f"language ({int(language.text_length.max())} tokens) + {t0 + steps} steps exceed "
                f"max_position_embeddings={config.max_position_embeddings}"
            )
        step_index = torch.arange(t0, t0 + steps, device=device).expand(batch, steps)
        step_pos = language.text_length.unsqueeze(1) + step_index
        parts = []  # (embeddings, modality type, step, valid, position) of each block
        if cache is None:
            m = language.features.shape[1]
            lang_step = torch.full((batch, m), -1, dtype=torch.long, device=device)
            lang_embeds = self.language_adapter(language.features.to(device=device, dtype=dtype))
            lang_pos = torch.arange(m, device=device).expand(batch, m)
            parts.append((lang_embeds, TOKEN_LANGUAGE, lang_step, language.mask.to(device), lang_pos))
        frame_embeds = self.frame_adapter(frame_features.to(dtype=dtype))
        parts.append((frame_embeds, TOKEN_FRAME, step_index, valid, step_pos))
        action_embeds = self.action_embeddings(prev_actions.clamp(0, config.num_actions - 1))
        parts.append((action_embeds, TOKEN_ACTION, step_index - 1, valid & (step_index >= 1), step_pos - 1))
        if config.use_map:
            map_embeds = frame_embeds.new_zeros(batch, steps, config.hidden_size)
            if bool(valid.any()):  # padded steps' map tokens are masked out: encode only the real ones
                encoded = self.map_encoder(maps.to(device=device, dtype=dtype)[valid])
                map_embeds = map_embeds.to(encoded.dtype).index_put((valid,), encoded)
            parts.append((map_embeds, TOKEN_MAP, step_index, valid, step_pos))
        hidden = torch.cat([p[0] for p in parts], dim=1)
        token_type = torch.cat(
            [torch.full(p[2].shape, p[1], dtype=torch.long, device=device) for p in parts], dim=1
        )
        positions = torch.cat([p[4] for p in parts], dim=1).clamp(min=0)
        hidden = hidden + self.token_type_embeddings(token_type)
        hidden = hidden + sinusoidal_positions(positions, hidden.shape[-1]).to(hidden.dtype)
        hidden = self.embed_dropout(self.embed_norm(hidden))
        return _Tokens(
            hidden,
            token_type,
            torch.cat([p[2] for p in parts], dim=1),
            torch.cat([p[3] for p in parts], dim=1),
        )

    def _run_layers(
        self, tokens: _Tokens, cache: LiamCache | None, use_cache: bool, attentions: bool, hidden_states: bool
    ) -> _LayerOutput:
        """Run every layer for the new tokens against the cached and new keys (docs/design.md 1.4's mask).

        Append their keys, values and metadata to the cache (a new one with `use_cache`).
        """
        past_len = cache.get_seq_length() if cache is not None else 0
        if cache is not None and past_len:
            key_type = torch.cat([cache.token_type, tokens.token_type], dim=1)
            key_step = torch.cat([cache.token_step, tokens.token_step], dim=1)
            key_valid = torch.cat([cache.token_valid, tokens.token_valid], dim=1)
        else:
            key_type, key_step, key_valid = tokens.token_type, tokens.token_step, tokens.token_valid
        mask = liam_attention_mask(
            tokens.token_type, tokens.token_step, tokens.token_valid, key_type, key_step, key_valid,
            self.config.num_input_actions, past_len,
        )  # fmt: skip
        new_cache = cache if cache is not None else (LiamCache(len(self.layers)) if use_cache else None)
        eager = attentions or self.config._attn_implementation == "eager"
        hidden, all_hidden, all_attentions = tokens.hidden, [tokens.hidden], []
        for index, layer in enumerate(self.layers):
            past_key = cache.key_cache[index] if cache is not None else None
            past_value = cache.value_cache[index] if cache is not None else None
            hidden, key, value, weights = layer(hidden, mask, past_key, past_value, eager=eager)
            all_hidden.append(hidden)
            all_attentions.append(weights)
            if new_cache is not None:
                new_cache.key_cache[index] = key
                new_cache.value_cache[index] = value
        if new_cache is not None:
            new_cache.token_type, new_cache.token_step, new_cache.token_valid = key_type, key_step, key_valid
        return _LayerOutput(
            hidden,
            new_cache,
            tuple(all_hidden) if hidden_states else None,
            tuple(all_attentions) if attentions else None,
        )

    def _heads(
        self, frame_hidden: torch.Tensor, frame_features: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Action logits (tied decoder), object logits (raw frame skip) and progress at the frames."""
        dtype = self.token_type_embeddings.weight.dtype
        action_logits = self.action_decoder(self.action_head(frame_hidden))
        object_logits = self.object_head(frame_hidden + self.object_skip(frame_features.to(dtype=dtype)))
        progress = torch.sigmoid(self.progress_head(frame_hidden)).squeeze(-1)
        return action_logits, object_logits, progress

    def _loss_output(self, sums: dict[str, torch.Tensor], counts: dict[str, torch.Tensor]) -> dict[str, Any]:
        """The loss fields of the output: the weighted loss, each term's mean, and the sums and counts."""
        means = {name: sums[name] / counts[name].clamp(min=1) for name in sums}
        return {
            "loss": weighted_loss(sums, counts, self.config),
            "loss_action": means["action"],
            "loss_object": means.get("object"),
            "loss_progress": means.get("progress"),
            "loss_sums": sums,
            "loss_counts": counts,
        }

    def loss_masks(
        self,
        labels: torch.Tensor,
        object_labels: torch.Tensor | None = None,
        step_mask: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        """(B, T) bool: the steps each loss term counts (docs/design.md 1.5).

        The one place of the rule: actions at real, labelled, non-pad steps; objects at labelled steps of the
        interaction actions (or every labelled step with object_loss_steps="all"); progress at every real
        step.
        """
        config = self.config
        valid = torch.ones_like(labels, dtype=torch.bool) if step_mask is None else step_mask.bool()
        valid = valid.to(labels.device)
        masks = {
            "action": valid & (labels != IGNORE_INDEX) & (labels != config.pad_action_id),
            "progress": valid,
        }
        if object_labels is not None:
            keep = valid & (object_labels.to(labels.device) != IGNORE_INDEX)
            if config.object_loss_steps == "interaction":
                interaction = torch.tensor(config.interaction_action_ids, device=labels.device)
                keep = keep & torch.isin(labels, interaction)
            masks["object"] = keep
        return masks

    def loss_terms(
        self,
        action_logits: torch.Tensor,
        object_logits: torch.Tensor,
        progress: torch.Tensor | None,
        labels: torch.Tensor,
        object_labels: torch.Tensor | None,
        step_mask: torch.Tensor,
    ) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
        """Each loss term as (sum over its steps, number of steps), unweighted.

        Progress only for full episodes (`progress` None on a cache: its target needs the episode length).
        """
        labels = labels.to(action_logits.device)
        masks = self.loss_masks(labels, object_labels, step_mask)
        sums = {"action": _cross_entropy_sum(action_logits, labels, masks["action"])}
        if object_labels is not None:
            sums["object"] = _cross_entropy_sum(
                object_logits, object_labels.to(labels.device), masks["object"]
            )
        if progress is not None:
            valid = masks["progress"]
            length = valid.sum(dim=1, keepdim=True).clamp(min=1).to(progress.dtype)
            target = (torch.arange(progress.shape[1], device=progress.device) + 1).to(progress.dtype) / length
            sums["progress"] = ((progress - target) ** 2 * valid.to(progress.dtype)).sum()
        counts = {name: masks[name].sum() for name in sums}
        return sums, counts


def weighted_loss(
    sums: dict[str, torch.Tensor], counts: dict[str, torch.Tensor], config: LiamConfig
) -> torch.Tensor:
    """`L = CE_action + w_o CE_object + w_p MSE_progress`, each term's sum divided by its step count.

    Counts over a larger batch than the sums normalise over that batch.
    """
    weights = {"action": 1.0, "object": config.object_loss_weight, "progress": config.progress_loss_weight}
    terms = [weights[name] * sums[name] / counts[name].clamp(min=1) for name in weights if name in sums]
    return sum(terms[1:], terms[0])


def _cross_entropy_sum(logits: torch.Tensor, targets: torch.Tensor, keep: torch.Tensor) -> torch.Tensor:
    """Summed cross-entropy over the kept positions (0 with a gradient path when none is kept)."""
    if not bool(keep.any()):
        return logits.sum() * 0.0
    return F.cross_entropy(logits[keep].float(), targets[keep].long(), reduction="sum")


# =================================================================================================
# Contrastive pre-training
# =================================================================================================


class LiamForContrastivePretraining(LiamPreTrainedModel):
    """Contrastive alignment of CLIP with the actions (docs/design.md 1.6, 1.7).

    Chosen by `config.pretraining_stage`: "image-action" (pairs of consecutive frames x unique actions, both
    KL directions) or "triple" (plus CLIP's text-image loss over episodes, weighted (1 - alpha, alpha)).
    """

    def __init__(self, config: LiamConfig) -> None:
        super().__init__(config)
        self.clip = build_open_clip_model(config.clip_model_config)
        self.fusion = LiamImageActionFusion(config)
        self.action_embeddings = nn.Embedding(config.num_actions, config.hidden_size)
        self.temperature = nn.Parameter(torch.tensor(float(config.temperature_init)))
        self.post_init()
        self._apply_stage()

    def _apply_stage(self) -> None:
        """Stage 1 trains the image tower, the fusion and the action embedding (docs/design.md 5.1).

        The text tower and CLIP's logit scale get no gradient there, so they are frozen (which also keeps DDP
        from waiting for their gradients). Stage 2 trains both towers.
        """
        image_action = self.config.pretraining_stage == "image-action"
        for name, param in self.clip.named_parameters():
            if not name.startswith("visual."):
                param.requires_grad_(not image_action)

    def _after_load(self) -> None:
        super()._after_load()
        self._apply_stage()

    def clamp_temperature(self) -> None:
        """Clamp the image-action temperature to [temperature_min, temperature_max].

        Call after optimizer.step.
        """
        with torch.no_grad():
            self.temperature.clamp_(self.config.temperature_min, self.config.temperature_max)

    def image_action_logits(
        self, image_features: torch.Tensor, action_ids: torch.Tensor, step_mask: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Similarities of all consecutive frame pairs with the batch's unique actions.

        (B, T, D) frame features, (B, T) actions -> (logits (P, U), pair targets (P,) as column indices,
        pair action ids (P,), unique action ids (U,)). A pair (t, t+1) counts when both frames are real and
        a_t is neither stop nor pad.
        """
        config = self.config
        batch, steps = action_ids.shape
        valid = (
            torch.ones(batch, steps, dtype=torch.bool, device=action_ids.device)
            if step_mask is None
            else step_mask.bool()
        )
        acts = action_ids[:, :-1]
        pair_valid = (
            valid[:, :-1]
            & valid[:, 1:]
            & (acts != config.stop_action_id)
            & (acts != config.pad_action_id)
            & (acts >= 0)
            & (acts < config.num_actions)
        )
        if not bool(pair_valid.any()):
            raise ValueError(
                "the batch holds no image-action pair (consecutive real frames with a real action)"
            )
        first = image_features[:, :-1][pair_valid]
        second = image_features[:, 1:][pair_valid]
        pair_actions = acts[pair_valid]
        dtype = self.action_embeddings.weight.dtype
        fused = self.fusion(first.to(dtype), second.to(dtype))
        unique, targets = torch.unique(pair_actions, sorted=True, return_inverse=True)
        columns = self.action_embeddings(unique)
        temperature = self.temperature.clamp(config.temperature_min, config.temperature_max)
        logits = F.normalize(fused, dim=-1) @ F.normalize(columns, dim=-1).t() / temperature
        return logits, targets, pair_actions, unique

    def forward(
        self,
        pixel_values: torch.FloatTensor | None = None,
        image_embeds: torch.FloatTensor | None = None,
        action_ids: torch.LongTensor | None = None,
        step_mask: torch.Tensor | None = None,
        input_ids: torch.LongTensor | None = None,
        text_embeds: torch.FloatTensor | None = None,
        text_attention_mask: torch.Tensor | None = None,
        return_dict: bool | None = None,
        **kwargs: Any,
    ) -> LiamContrastiveOutput | tuple:
        r"""Contrastive losses and matching accuracies.

        Args: pixel_values: (B, T, 3, S, S) episode frames (pairs are consecutive frames), or image_embeds (B,
            T, D). action_ids: (B, T) a_t between frame t and frame t+1 (stop and pad make no pair).
            step_mask: (B, T) 1 = real step. input_ids: (B, L, 77) instruction rows (triple stage; all-zero
            rows = padding), or text_embeds (B, m, D) with text_attention_mask (B, m): one pooled embedding
            per row.
        """
        _check_extra_kwargs(kwargs)
        config = self.config
        return_dict = True if return_dict is None else return_dict
        image_features, valid = self._episode_frames(pixel_values, image_embeds, action_ids, step_mask)
        logits, targets, pair_actions, unique = self.image_action_logits(image_features, action_ids, valid)
        loss_ia = image_action_loss(logits, targets)
        i2a_accuracy = (logits.argmax(dim=1) == targets).float().mean()
        temperature = self.temperature.detach().clamp(config.temperature_min, config.temperature_max)
        loss_ti = t2i_accuracy = logits_per_text = None
        loss = loss_ia
        if config.pretraining_stage == "triple":
            logits_per_text = self.text_image_logits(
                input_ids, text_embeds, text_attention_mask, image_features, valid
            )
            loss_ti = text_image_loss(logits_per_text)
            arange = torch.arange(logits_per_text.shape[0], device=logits_per_text.device)
            t2i_accuracy = (logits_per_text.argmax(dim=1) == arange).float().mean()
            loss = (1.0 - config.triple_alpha) * loss_ti + config.triple_alpha * loss_ia
        output = LiamContrastiveOutput(
            loss=loss,
            loss_image_action=loss_ia,
            loss_text_image=loss_ti,
            i2a_accuracy=i2a_accuracy,
            t2i_accuracy=t2i_accuracy,
            logits_per_pair=logits,
            pair_action_ids=pair_actions,
            unique_action_ids=unique,
            logits_per_text=logits_per_text,
            temperature=temperature,
        )
        return output if return_dict else output.to_tuple()

    def _episode_frames(
        self,
        pixel_values: torch.Tensor | None,
        image_embeds: torch.Tensor | None,
        action_ids: torch.Tensor | None,
        step_mask: torch.Tensor | None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Checked (B, T, D_clip) frame features and (B, T) validity.

        The features are the encoded pixels or the given embeddings.
        """
        if action_ids is None or action_ids.ndim != 2:
            raise ValueError(f"action_ids (B, T) are required; got {_shape(action_ids)}")
        if (pixel_values is None) == (image_embeds is None):
            raise ValueError(
                "pass exactly one of pixel_values (B, T, 3, S, S) or image_embeds (B, T, D_clip)"
            )
        frames = pixel_values if pixel_values is not None else image_embeds
        if tuple(frames.shape[:2]) != tuple(action_ids.shape):
            name = "pixel_values" if pixel_values is not None else "image_embeds"
            raise ValueError(
                f"{name} (B, T) = {tuple(frames.shape[:2])} but action_ids (B, T) = {tuple(action_ids.shape)}"
            )
        if step_mask is not None and tuple(step_mask.shape) != tuple(action_ids.shape):
            raise ValueError(f"step_mask must have shape {tuple(action_ids.shape)}; got {_shape(step_mask)}")
        valid = torch.ones_like(action_ids, dtype=torch.bool) if step_mask is None else step_mask.bool()
        if pixel_values is not None:
            return self.encode_frames(pixel_values, valid), valid
        dim = self.config.clip_embed_dim
        if image_embeds.ndim != 3 or image_embeds.shape[-1] != dim:
            raise ValueError(f"image_embeds must have shape (B, T, {dim}); got {_shape(image_embeds)}")
        return image_embeds, valid

    def text_image_logits(
        self,
        input_ids: torch.Tensor | None,
        text_embeds: torch.Tensor | None,
        text_attention_mask: torch.Tensor | None,
        image_features: torch.Tensor,
        valid: torch.Tensor,
    ) -> torch.Tensor:
        """(B, B) CLIP-scaled cosine similarities of instructions and frames (docs/design.md 1.7).

        Each episode's mean instruction embedding (one per sentence) with each episode's mean frame embedding
        (the triple stage).
        """
        if input_ids is not None:
            text_features, text_mask = self.encode_language(
                input_ids, text_attention_mask, granularity="sentence"
            )
        elif text_embeds is not None:
            if text_attention_mask is None or tuple(text_attention_mask.shape) != tuple(
                text_embeds.shape[:2]
            ):
                raise ValueError("text_attention_mask (B, m) is required with text_embeds (B, m, D)")
            text_features, text_mask = text_embeds, text_attention_mask.bool()
        else:
            raise ValueError(
                "the triple stage needs input_ids (B, L, 77) or text_embeds + text_attention_mask"
            )
        if text_features.shape[0] != image_features.shape[0]:
            raise ValueError(
                f"language batch size {text_features.shape[0]} != frames batch size {image_features.shape[0]}"
            )
        text_mean = _masked_mean(text_features, text_mask)
        image_mean = _masked_mean(image_features, valid)
        scale = self.clip.logit_scale.exp().clamp(max=100.0)
        return scale * F.normalize(text_mean, dim=-1) @ F.normalize(image_mean, dim=-1).t()


def image_action_loss(logits: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """Mean of KL(Q_I2A || softmax_rows(S)) (per pair) and KL(Q_A2I || softmax_cols(S)) (per action).

    Q[i, j] = 1 when pair i has action column j, normalised over rows (I2A) and over columns (A2I).
    """
    q = F.one_hot(targets, num_classes=logits.shape[1]).to(logits.dtype)
    q_i2a = q / q.sum(dim=1, keepdim=True)
    q_a2i = q / q.sum(dim=0, keepdim=True)
    kl_i2a = F.kl_div(F.log_softmax(logits, dim=1), q_i2a, reduction="batchmean")
    kl_a2i = F.kl_div(F.log_softmax(logits, dim=0).t(), q_a2i.t(), reduction="batchmean")
    return (kl_i2a + kl_a2i) / 2


def text_image_loss(logits_per_text: torch.Tensor) -> torch.Tensor:
    """CLIP's symmetric cross-entropy: the i-th instruction belongs to the i-th episode."""
    labels = torch.arange(logits_per_text.shape[0], device=logits_per_text.device)
    return (F.cross_entropy(logits_per_text, labels) + F.cross_entropy(logits_per_text.t(), labels)) / 2


def _masked_mean(features: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    weights = mask.to(features.dtype).unsqueeze(-1)
    return (features * weights).sum(dim=1) / weights.sum(dim=1).clamp(min=1)


__all__ = [
    "LiamActionOutput",
    "LiamCache",
    "LiamContrastiveOutput",
    "LiamEpisodes",
    "LiamForActionPrediction",
    "LiamForContrastivePretraining",
    "LiamPreTrainedModel",
    "LiamStepOutput",
    "build_open_clip_model",
    "eval_mode",
    "image_action_loss",
    "liam_attention_mask",
    "text_image_loss",
    "weighted_loss",
]
