"""LIAM processor and the ALFRED vocabularies (docs/design.md 6).

This file is copied beside saved weights as remote code, so it imports only
numpy, torch, transformers, open_clip and PIL.
"""

from __future__ import annotations

import gzip
import re
import string
from collections.abc import Mapping, Sequence
from functools import lru_cache
from typing import Any

import numpy as np
import torch
from PIL import Image
from transformers import BatchFeature, CLIPTokenizer, PreTrainedTokenizerBase
from transformers.processing_utils import ProcessorMixin

from .vocabulary_liam import (
    ACTIONS,
    API_TO_DISCRETE,
    EXECUTABLE_ACTIONS,
    IGNORE_INDEX,
    INTERACTION_ACTIONS,
    LANGUAGE_GRANULARITIES,
    NO_OBJECT,
    OBJECTS,
    PAD_ACTION,
    STOP_ACTION,
    checked_vocabularies,
)

# --- Vocabularies (docs/design.md 6): ids of the default (ALFRED) lists ------------------

ACTION_TO_ID: dict[str, int] = {name: i for i, name in enumerate(ACTIONS)}
OBJECT_TO_ID: dict[str, int] = {name: i for i, name in enumerate(OBJECTS)}
STOP_ACTION_ID = ACTION_TO_ID[STOP_ACTION]
PAD_ACTION_ID = ACTION_TO_ID[PAD_ACTION]
#: The real classes that metrics average over and a model predicts (every action but pad).
NUM_REAL_ACTIONS = len(ACTIONS) - 1
#: Language granularities (docs/design.md 1.2).
GRANULARITIES = LANGUAGE_GRANULARITIES


def _lookup_action(name: str, table: Mapping[str, int], where: str) -> int:
    discrete = API_TO_DISCRETE.get(name, name)
    if discrete == PAD_ACTION or discrete not in table:
        place = f" in {where}" if where else ""
        real = [n for n in table if n != PAD_ACTION]
        raise ValueError(
            f"unknown action {name!r}{place}; expected one of {real} or an ALFRED api name "
            f"{list(API_TO_DISCRETE)}"
        )
    return table[discrete]


def _lookup_object(name: str | None, table: Mapping[str, int], where: str) -> int:
    if name is None:
        return table[NO_OBJECT]
    if name not in table:
        place = f" in {where}" if where else ""
        raise ValueError(
            f"unknown object class {name!r}{place}; expected one of the {len(table)} classes {list(table)}"
        )
    return table[name]


def action_id(name: str, where: str = "") -> int:
    """Id in the default (ALFRED) vocabulary of an action by its discrete or api name.

    The discrete name is like `LookDown_15`, the api name `LookDown`; `<<pad>>` is padding, not an action.
    """
    return _lookup_action(name, ACTION_TO_ID, where)


def object_id(name: str | None, where: str = "") -> int:
    """Id in the default (ALFRED) vocabulary of an object class; `None` means no object."""
    return _lookup_object(name, OBJECT_TO_ID, where)


# --- Processor ----------------------------------------------------------------------------------


#: open_clip's default preprocessing (OpenAI CLIP statistics).
OPENAI_CLIP_MEAN: tuple[float, float, float] = (0.48145466, 0.4578275, 0.40821073)
OPENAI_CLIP_STD: tuple[float, float, float] = (0.26862954, 0.26130258, 0.27577711)
#: Side of the semantic maps the model takes (maps are average-pooled to it).
MAP_SIZE = 60

_SENTENCE_BOUNDARY = re.compile(r"(?<=[.!?])\s+")


def clean_text(text: str) -> str:
    """Clean text exactly as open_clip's default CLIP tokenizer does.

    That is ftfy, HTML unescape, white space, lower case.
    """
    from open_clip.tokenizer import basic_clean, whitespace_clean

    return whitespace_clean(basic_clean(text)).lower()


@lru_cache(maxsize=1)
def _clip_bpe_vocab() -> tuple[dict[str, int], tuple[tuple[str, str], ...]]:
    """The CLIP BPE vocabulary and merges, built from the file open_clip ships (no download)."""
    from open_clip.tokenizer import bytes_to_unicode, default_bpe

    with gzip.open(default_bpe()) as f:
        lines = f.read().decode("utf-8").split("\n")
    # Same slice as open_clip.tokenizer.SimpleTokenizer: 49152 - 256 - 2 merges after the version line.
    merges = tuple(tuple(line.split()) for line in lines[1 : 49152 - 256 - 2 + 1])
    symbols = list(bytes_to_unicode().values())
    vocab_list = symbols + [s + "</w>" for s in symbols] + ["".join(m) for m in merges]
    vocab_list += ["<|startoftext|>", "<|endoftext|>"]  # open_clip's <start_of_text> / <end_of_text>
    return {token: i for i, token in enumerate(vocab_list)}, merges


def build_clip_tokenizer(context_length: int = 77) -> CLIPTokenizer:
    """A transformers `CLIPTokenizer` whose ids equal open_clip's `SimpleTokenizer`, built offline.

    Its own padding uses the end-of-text id (the transformers convention); `LiamProcessor.encode_text`
    pads with id 0 as open_clip does. ("!", id 0, cannot be the pad token: transformers would then split
    every "!" out of the text as a special token and change the ids of "!!".)
    """
    vocab, merges = _clip_bpe_vocab()
    return CLIPTokenizer(vocab=dict(vocab), merges=list(merges), model_max_length=context_length)


def _open_clip_text_cfg(clip_model_config: Mapping[str, Any]) -> dict[str, Any]:
    return dict(clip_model_config.get("text_cfg") or clip_model_config.get("multimodal_cfg") or {})


def check_tokenizer_supported(clip_model_config: Mapping[str, Any], name: str = "") -> None:
    """Raise if the open_clip model does not use the CLIP BPE tokenizer this processor reproduces."""
    text_cfg = _open_clip_text_cfg(clip_model_config)
    label = f"open_clip model {name!r}" if name else "the open_clip model config"
    kwargs = text_cfg.get("tokenizer_kwargs") or {}
    problem = None
    if text_cfg.get("hf_tokenizer_name"):
        problem = f"a Hugging Face tokenizer ({text_cfg['hf_tokenizer_name']!r})"
    elif text_cfg.get("tokenizer_type", "") == "tiktoken":
        problem = "a tiktoken tokenizer"
    elif "siglip" in name.lower():
        problem = "the SigLIP tokenizer"
    elif kwargs.get("clean", "lower") != "lower" or kwargs.get("reduction_mask"):
        problem = f"tokenizer options {kwargs}"
    elif int(text_cfg.get("vocab_size", 49408)) != 49408:
        problem = f"a text vocabulary of {text_cfg['vocab_size']} tokens"
    if problem:
        raise ValueError(
            f"{label} uses {problem}; LiamProcessor reproduces only open_clip's CLIP BPE tokenizer "
            "(vocab_size 49408, clean='lower'), as used by ViT-B-32, RN50 and MobileCLIP"
        )


def image_preprocess_settings(
    clip_model_config: Mapping[str, Any], name: str = "", pretrained: str | None = None
) -> dict[str, Any]:
    """Image size / mean / std / interpolation / resize mode as open_clip resolves them for inference.

    Order as in `open_clip.create_model`: defaults, then the config's `preprocess_cfg`, then the
    pretrained tag's settings (a local checkpoint file adds none); the size is the vision tower's.
    """
    from dataclasses import asdict

    import open_clip
    from open_clip.transform import PreprocessCfg, merge_preprocess_dict

    cfg = merge_preprocess_dict(asdict(PreprocessCfg()), dict(clip_model_config.get("preprocess_cfg") or {}))
    if pretrained and name:
        tag_cfg = open_clip.get_pretrained_cfg(name, pretrained)
        if tag_cfg:
            cfg = merge_preprocess_dict(cfg, tag_cfg)
    vision_size = (clip_model_config.get("vision_cfg") or {}).get("image_size")
    size = vision_size if vision_size is not None else cfg["size"]
    size = list(size) if isinstance(size, (list, tuple)) else int(size)
    return {
        "image_size": size,
        "image_mean": [float(x) for x in cfg["mean"]],
        "image_std": [float(x) for x in cfg["std"]],
        "interpolation": str(cfg["interpolation"]),
        "resize_mode": str(cfg["resize_mode"]),
        "fill_color": int(cfg["fill_color"]),
    }


def _decode(ids: Any, names: Sequence[str], what: str) -> Any:
    """Names of integer ids, nested as the ids are."""
    if isinstance(ids, (torch.Tensor, np.ndarray)):
        if (
            ids.dtype.is_floating_point
            if isinstance(ids, torch.Tensor)
            else np.issubdtype(ids.dtype, np.floating)
        ):
            raise TypeError(
                f"decode needs integer {what} ids, got {_describe(ids)} (take .argmax(-1) of logits)"
            )
        ids = ids.tolist()
    if isinstance(ids, (list, tuple)):
        return [_decode(i, names, what) for i in ids]
    index = int(ids)
    if not 0 <= index < len(names):
        raise ValueError(f"{what} id {index} is outside the vocabulary [0, {len(names)})")
    return names[index]


def _describe(value: Any) -> str:
    if isinstance(value, (np.ndarray, torch.Tensor)):
        return f"{type(value).__name__} of shape {tuple(value.shape)} and dtype {value.dtype}"
    return type(value).__name__


class LiamProcessor(ProcessorMixin):
    """Turns ALFRED episodes into LIAM model inputs (docs/design.md 3).

    `processor(instructions=..., frames=..., actions=..., objects=..., maps=...)` takes one list entry per
    episode and returns a `BatchFeature` with `input_ids` (B, L, context_length), `text_attention_mask`
    (B, L), `pixel_values` (B, T, 3, S, S), `action_ids` (B, T) padded with 13, `labels` and `object_labels`
    (B, T) padded with -100, `maps` (B, T, C, 60, 60), `step_mask` (B, T) and `lengths` (B,), each only
    when its inputs are given. The settings (language granularity, image preprocessing, map channels)
    are saved with `save_pretrained`.
    """

    def __init__(
        self,
        tokenizer: PreTrainedTokenizerBase | None = None,
        language_granularity: str = "word",
        image_size: int | Sequence[int] = 224,
        image_mean: Sequence[float] = OPENAI_CLIP_MEAN,
        image_std: Sequence[float] = OPENAI_CLIP_STD,
        interpolation: str = "bicubic",
        resize_mode: str = "shortest",
        fill_color: int = 0,
        context_length: int = 77,
        map_channels: int | None = None,
        clip_model_name: str | None = None,
        action_names: Sequence[str] | None = None,
        object_names: Sequence[str] | None = None,
        **kwargs: Any,
    ) -> None:
        vocabularies = checked_vocabularies(action_names, object_names, "LiamProcessor")
        self.action_names, self.object_names = vocabularies
        self._action_to_id = {name: i for i, name in enumerate(self.action_names)}
        self._object_to_id = {name: i for i, name in enumerate(self.object_names)}
        if tokenizer is None:
            tokenizer = build_clip_tokenizer(context_length)
        if language_granularity not in GRANULARITIES:
            raise ValueError(
                f"language_granularity must be one of {GRANULARITIES}, got {language_granularity!r}"
            )
        if interpolation not in ("bicubic", "bilinear"):
            raise ValueError(f"interpolation must be 'bicubic' or 'bilinear', got {interpolation!r}")
        if resize_mode not in ("shortest", "longest", "squash"):
            raise ValueError(f"resize_mode must be 'shortest', 'longest' or 'squash', got {resize_mode!r}")
        if len(image_mean) != 3 or len(image_std) != 3:
            raise ValueError(f"image_mean and image_std need 3 values, got {image_mean!r} and {image_std!r}")
        if map_channels is not None and int(map_channels) < 1:
            raise ValueError(f"map_channels must be a positive int or None, got {map_channels!r}")
        self.language_granularity = language_granularity
        self.image_size = list(image_size) if isinstance(image_size, (list, tuple)) else int(image_size)
        self.image_mean = [float(x) for x in image_mean]
        self.image_std = [float(x) for x in image_std]
        self.interpolation = interpolation
        self.resize_mode = resize_mode
        self.fill_color = int(fill_color)
        self.context_length = int(context_length)
        self.map_channels = None if map_channels is None else int(map_channels)
        self.clip_model_name = clip_model_name
        self._image_transform = None
        super().__init__(tokenizer, **kwargs)

    # -- construction ---------------------------------------------------------------------------

    @classmethod
    def from_open_clip(
        cls,
        name: str,
        clip_model_config: Mapping[str, Any] | None = None,
        *,
        pretrained: str | None = None,
        language_granularity: str = "word",
        map_channels: int | None = None,
        action_names: Sequence[str] | None = None,
        object_names: Sequence[str] | None = None,
    ) -> LiamProcessor:
        """Build offline from an open_clip model name (or its config dict).

        `pretrained` (a tag) only selects that tag's image statistics, nothing is downloaded. The vocabularies
        default to ALFRED's.
        """
        if clip_model_config is None:
            import open_clip

            clip_model_config = open_clip.get_model_config(name)
            if clip_model_config is None:
                raise ValueError(
                    f"unknown open_clip model name {name!r}; pass clip_model_config (an open_clip model "
                    "config dict) or one of open_clip.list_models()"
                )
        check_tokenizer_supported(clip_model_config, name)
        text_cfg = _open_clip_text_cfg(clip_model_config)
        context_length = int(text_cfg.get("context_length", 77))
        return cls(
            tokenizer=build_clip_tokenizer(context_length),
            language_granularity=language_granularity,
            context_length=context_length,
            map_channels=map_channels,
            clip_model_name=name,
            action_names=action_names,
            object_names=object_names,
            **image_preprocess_settings(clip_model_config, name, pretrained),
        )

    @classmethod
    def from_config(cls, config: Any) -> LiamProcessor:
        """Build the processor that matches a `LiamConfig`.

        Its backbone config (with the pretrained tag's image statistics), language granularity, map channels
        (None when `use_map` is off) and vocabularies.
        """
        clip_model_config = dict(getattr(config, "clip_model_config", None) or {}) or None
        pretrained = getattr(config, "clip_pretrained", None)
        tag_cfg = getattr(config, "clip_preprocess_cfg", None)
        if clip_model_config is not None and tag_cfg:
            clip_model_config["preprocess_cfg"] = {
                **(clip_model_config.get("preprocess_cfg") or {}),
                **tag_cfg,
            }
            pretrained = None  # its settings are already in tag_cfg
        return cls.from_open_clip(
            getattr(config, "clip_model_name", "") or "",
            clip_model_config,
            pretrained=pretrained,
            language_granularity=getattr(config, "language_granularity", "word"),
            map_channels=getattr(config, "map_channels", None) if getattr(config, "use_map", True) else None,
            action_names=getattr(config, "action_names", None),
            object_names=getattr(config, "object_names", None),
        )

    def preprocessing_settings(self) -> dict[str, Any]:
        """What turns frames and text into CLIP inputs: image size, normalisation, resize, token length."""
        keys = ("image_size", "image_mean", "image_std", "interpolation", "resize_mode", "fill_color")
        return {key: getattr(self, key) for key in (*keys, "context_length")}

    def check_config(self, config: Any) -> None:
        """Fail fast unless this processor makes inputs for a model with `config` (a `LiamConfig`).

        The same action and object vocabularies, language granularity, token length, image size and map
        channels. Loading a model with its processor calls it, as open_clip checks its special tokens.
        """
        expected = {
            "action_names": list(config.action_names),
            "object_names": list(config.object_names),
            "language_granularity": config.language_granularity,
            "context_length": config.context_length,
        }
        if config.use_images:
            expected["image_size"] = config.image_size
        if config.use_map:
            expected["map_channels"] = config.map_channels
        found = {key: getattr(self, key) for key in expected}
        if found.get("image_size") is not None and isinstance(found["image_size"], list):
            found["image_size"] = (
                found["image_size"][0] if len(set(found["image_size"])) == 1 else found["image_size"]
            )
        wrong = [
            key
            for key in expected
            if found[key] != expected[key] and not (key == "map_channels" and found[key] is None)
        ]
        if wrong:
            detail = "; ".join(
                f"{key}: processor {found[key]!r}, model config {expected[key]!r}" for key in wrong
            )
            raise ValueError(f"the processor does not match the model: {detail}")

    def save_pretrained(self, save_directory: Any, push_to_hub: bool = False, **kwargs: Any) -> Any:
        """Save tokenizer and settings.

        The tokenizer is saved without the truncation state of the last call, so saving is deterministic.
        """
        backend = getattr(self.tokenizer, "backend_tokenizer", None)
        if backend is not None:
            backend.no_truncation()
            backend.no_padding()
        return super().save_pretrained(save_directory, push_to_hub=push_to_hub, **kwargs)

    # -- language -------------------------------------------------------------------------------

    def _granularity(self, granularity: str | None) -> str:
        granularity = granularity or self.language_granularity
        if granularity not in GRANULARITIES:
            raise ValueError(f"language_granularity must be one of {GRANULARITIES}, got {granularity!r}")
        return granularity

    def split_instruction(
        self, instruction: str | Sequence[str], granularity: str | None = None, where: str = "instruction"
    ) -> list[str]:
        """The text units of one instruction: its words, its sentences, or (token) the joined text.

        A list is goal first, then step instructions; at "sentence" granularity each list entry is one
        sentence, and a plain string is split after . ! ?. Words are the white-space separated pieces of
        the cleaned text with surrounding punctuation removed (pure punctuation is dropped).
        """
        granularity = self._granularity(granularity)
        if isinstance(instruction, str):
            parts = [instruction]
        elif isinstance(instruction, Sequence) and all(isinstance(p, str) for p in instruction):
            parts = list(instruction)
        else:
            raise TypeError(
                f"{where} must be a string or a list of strings (goal, then steps), got {instruction!r}"
            )
        parts = [clean_text(p) for p in parts]
        parts = [p for p in parts if p]
        if not parts:
            raise ValueError(f"{where} is empty; expected a goal and step instructions")
        if granularity == "token":
            return [" ".join(parts)]
        if granularity == "sentence":
            if isinstance(instruction, str):
                return [s for s in _SENTENCE_BOUNDARY.split(parts[0]) if s]
            return parts
        words = [w.strip(string.punctuation) for p in parts for w in p.split()]
        words = [w for w in words if w]
        if not words:
            raise ValueError(f"{where} has no words (only punctuation): {instruction!r}")
        return words

    def _encode_ids(self, texts: Sequence[str]) -> list[list[int]]:
        """Body+special ids of each cleaned text, truncated to the context length keeping the end token."""
        if not texts:
            return []
        enc = self.tokenizer(
            list(texts),
            truncation=True,
            max_length=self.context_length,
            padding=False,
            split_special_tokens=True,
        )
        return [list(ids) for ids in enc["input_ids"]]

    def _pad_rows(self, rows: Sequence[Sequence[int]]) -> np.ndarray:
        out = np.zeros((len(rows), self.context_length), dtype=np.int64)
        for i, ids in enumerate(rows):
            out[i, : len(ids)] = ids
        return out

    def encode_text(self, texts: str | Sequence[str]) -> torch.Tensor:
        """open_clip-identical token ids, one row per text: LongTensor (N, context_length), padded with 0."""
        if isinstance(texts, str):
            texts = [texts]
        return torch.from_numpy(self._pad_rows(self._encode_ids([clean_text(t) for t in texts])))

    def tokenize_units(self, units: Sequence[str]) -> torch.Tensor:
        """Token rows (N, context_length) of text units as `split_instruction` returns them.

        Word or sentence granularity: row i equals the row of unit i in `tokenize_instruction`.
        """
        return torch.from_numpy(self._pad_rows(self._encode_ids(list(units))))

    def _instruction_rows(self, instruction: str | Sequence[str], granularity: str, where: str) -> np.ndarray:
        units = self.split_instruction(instruction, granularity, where)
        if granularity != "token":
            return self._pad_rows(self._encode_ids(units))
        ids = self.tokenizer(units[0], add_special_tokens=False, split_special_tokens=True)["input_ids"]
        body = self.context_length - 2
        bos, eos = self.tokenizer.bos_token_id, self.tokenizer.eos_token_id
        chunks = [ids[i : i + body] for i in range(0, max(len(ids), 1), body)]
        return self._pad_rows([[bos, *chunk, eos] for chunk in chunks])

    def tokenize_instruction(
        self, instruction: str | Sequence[str], granularity: str | None = None
    ) -> torch.Tensor:
        """Token rows of one instruction at the processor's granularity: LongTensor (L, context_length).

        word / sentence: one CLIP-tokenised unit per row. token: the joined instruction cut into chunks of
        context_length - 2 BPE tokens, each framed by start and end tokens.
        """
        granularity = self._granularity(granularity)
        return torch.from_numpy(self._instruction_rows(instruction, granularity, "instruction"))

    def tokenize_instructions(
        self, instructions: Sequence[str | Sequence[str]], granularity: str | None = None
    ) -> dict[str, torch.Tensor]:
        """A batch of instructions.

        `input_ids` (B, L, context_length) with all-zero padding rows, and `text_attention_mask` (B, L).
        """
        out = self._batch_text(instructions, self._granularity(granularity))
        return {k: torch.from_numpy(v) for k, v in out.items()}

    def _batch_text(self, instructions: Any, granularity: str) -> dict[str, np.ndarray]:
        self._check_batch_list(instructions, "instructions")
        rows = [
            self._instruction_rows(ins, granularity, f"instructions[{i}]")
            for i, ins in enumerate(instructions)
        ]
        length = max(r.shape[0] for r in rows) if rows else 0
        input_ids = np.zeros((len(rows), length, self.context_length), dtype=np.int64)
        mask = np.zeros((len(rows), length), dtype=np.int64)
        for i, r in enumerate(rows):
            input_ids[i, : r.shape[0]] = r
            mask[i, : r.shape[0]] = 1
        return {"input_ids": input_ids, "text_attention_mask": mask}

    # -- images ---------------------------------------------------------------------------------

    @property
    def image_transform(self) -> Any:
        """open_clip's own inference transform for these settings (resize, centre crop, normalise)."""
        if self._image_transform is None:
            import open_clip

            size = tuple(self.image_size) if isinstance(self.image_size, list) else self.image_size
            self._image_transform = open_clip.image_transform(
                size,
                is_train=False,
                mean=tuple(self.image_mean),
                std=tuple(self.image_std),
                resize_mode=self.resize_mode,
                interpolation=self.interpolation,
                fill_color=self.fill_color,
            )
        return self._image_transform

    @staticmethod
    def _to_pil(frame: Any, where: str) -> Image.Image:
        if isinstance(frame, Image.Image):
            return frame
        if isinstance(frame, torch.Tensor):
            frame = frame.detach().cpu().numpy()
        message = f"{where}: expected a PIL image or an HxWx3 uint8 array, got {_describe(frame)}"
        if not isinstance(frame, np.ndarray):
            raise TypeError(message)
        if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
            raise ValueError(message)
        return Image.fromarray(frame)

    def preprocess_images(self, frames: Sequence[Any], where: str = "frames") -> torch.Tensor:
        """CLIP-preprocess frames (PIL or HxWx3 uint8).

        FloatTensor (N, 3, S, S), as open_clip's preprocess.
        """
        resized = self.resize_images(frames, where)
        if resized is not None:
            return self.normalize_images(resized)
        pils = self._pils(frames, where)
        if not pils:
            return self._no_frames(torch.float32)
        return torch.stack([self.image_transform(img) for img in pils]).to(torch.float32)

    def resize_images(self, frames: Sequence[Any], where: str = "frames") -> torch.Tensor | None:
        """The frames after the transform's PIL steps (resize, crop, RGB): (N, 3, S, S) uint8, channels first.

        `preprocess_images` is `normalize_images` of it, so a frame can be kept in a quarter of the bytes of
        its pixel values. None when the transform does not end in open_clip's ToTensor + Normalize.
        """
        stages = self._uint8_stages()
        if stages is None:
            return None
        pils = self._pils(frames, where)
        if not pils:
            return self._no_frames(torch.uint8)
        arrays = []
        for img in pils:
            for step in stages[0]:
                img = step(img)
            arrays.append(np.asarray(img, dtype=np.uint8))
        # the channels-first copy is made of the bytes: 2.6x faster than converting the strided float view
        return torch.from_numpy(np.stack(arrays)).permute(0, 3, 1, 2).contiguous()

    def normalize_images(self, resized: torch.Tensor) -> torch.Tensor:
        """`resize_images`'s uint8 frames as pixel values: float32 x / 255, (x - mean) / std in place.

        The arithmetic of open_clip's ToTensor + Normalize, on the whole batch at once.
        """
        stages = self._uint8_stages()
        if stages is None:
            raise ValueError("normalize_images: this processor's image transform has no uint8 stage")
        if not isinstance(resized, torch.Tensor) or resized.dtype != torch.uint8 or resized.ndim != 4:
            raise TypeError(
                f"normalize_images expects resize_images' (N, 3, S, S) uint8 tensor, got {_describe(resized)}"
            )
        normalize = stages[1]
        mean = torch.as_tensor(normalize.mean, dtype=torch.float32)[None, :, None, None]
        std = torch.as_tensor(normalize.std, dtype=torch.float32)[None, :, None, None]
        return resized.to(torch.float32).div_(255).sub_(mean).div_(std)

    def _uint8_stages(self) -> tuple[list[Any], Any] | None:
        """(the transform's PIL steps, its Normalize) when it ends in ToTensor + Normalize, else None."""
        steps = list(getattr(self.image_transform, "transforms", []))
        if [type(step).__name__ for step in steps[-2:]] != ["MaybeToTensor", "Normalize"]:
            return None
        return steps[:-2], steps[-1]

    def _no_frames(self, dtype: torch.dtype) -> torch.Tensor:
        size = self.image_size if isinstance(self.image_size, list) else [self.image_size] * 2
        return torch.zeros((0, 3, *size), dtype=dtype)

    def _pils(self, frames: Sequence[Any], where: str) -> list[Image.Image]:
        """The frames as PIL images; a single frame where a list is expected raises naming `where`."""
        if isinstance(frames, Image.Image) or (
            isinstance(frames, (np.ndarray, torch.Tensor)) and frames.ndim != 4
        ):
            raise TypeError(
                f"{where} must be a list of frames (or a (N, H, W, 3) uint8 array), got {_describe(frames)}"
            )
        return [self._to_pil(f, f"{where}[{i}]") for i, f in enumerate(frames)]

    # -- actions, objects, maps -------------------------------------------------------------------

    def encode_actions(self, actions: Sequence[str], where: str = "actions") -> list[int]:
        """Action ids (docs/design.md 6.1) of ALFRED api or discrete names.

        Unknown names raise naming the step.
        """
        if isinstance(actions, str):
            raise TypeError(f"{where} must be a list of action names, got the string {actions!r}")
        ids = []
        for t, name in enumerate(actions):
            if name == PAD_ACTION:
                raise ValueError(f"{where}, step {t}: {PAD_ACTION!r} is padding, not an action")
            if not isinstance(name, str):
                raise TypeError(f"{where}, step {t}: expected an action name, got {name!r}")
            ids.append(_lookup_action(name, self._action_to_id, f"{where}, step {t}"))
        return ids

    def encode_objects(self, objects: Sequence[str | None], where: str = "objects") -> list[int]:
        """Object ids (docs/design.md 6.2).

        None is NoObject and an ALFRED object id counts by its class.
        """
        if isinstance(objects, str):
            raise TypeError(f"{where} must be a list of object classes, got the string {objects!r}")
        ids = []
        for t, name in enumerate(objects):
            if name is not None and not isinstance(name, str):
                raise TypeError(f"{where}, step {t}: expected an object class or None, got {name!r}")
            if isinstance(name, str) and "|" in name:
                name = name.split("|", 1)[0]
            ids.append(_lookup_object(name, self._object_to_id, f"{where}, step {t}"))
        return ids

    def decode_actions(self, ids: Sequence[Any] | np.ndarray | torch.Tensor) -> list[Any]:
        """Action names of ids of any shape.

        (T,) -> [names], (B, T) -> [[names] per episode]; a scalar gives one name. Pass ids, not logits (take
        `logits.argmax(-1)` first).
        """
        return _decode(ids, self.action_names, "action")

    def decode_objects(self, ids: Sequence[Any] | np.ndarray | torch.Tensor) -> list[Any]:
        """Object class names of ids of any shape, as `decode_actions`."""
        return _decode(ids, self.object_names, "object")

    def preprocess_maps(self, maps: Any, where: str = "maps") -> torch.Tensor:
        """Average-pool per-step maps (T, C, H, W) to (T, C, 60, 60); H and W must be multiples of 60."""
        return torch.from_numpy(self._pool_map(maps, where))

    def _pool_map(self, maps: Any, where: str) -> np.ndarray:
        if isinstance(maps, torch.Tensor):
            maps = maps.detach().cpu().numpy()
        if not isinstance(maps, np.ndarray):
            raise TypeError(f"{where}: expected an array of shape (T, C, H, W), got {_describe(maps)}")
        if maps.ndim != 4:
            raise ValueError(
                f"{where}: expected an array of shape (T, C, H, W), got shape {tuple(maps.shape)}"
            )
        steps, channels, height, width = maps.shape
        if self.map_channels is not None and channels != self.map_channels:
            hint = ""
            if maps.shape[-1] == self.map_channels:
                hint = " (it looks channels-last: transpose (T, H, W, C) to (T, C, H, W))"
            raise ValueError(
                f"{where}: expected {self.map_channels} map channels in dim 1 of (T, C, H, W), got shape "
                f"{tuple(maps.shape)}{hint}"
            )
        if height % MAP_SIZE or width % MAP_SIZE or height == 0 or width == 0:
            raise ValueError(
                f"{where}: map height and width must be positive multiples of {MAP_SIZE} to pool to "
                f"{MAP_SIZE}x{MAP_SIZE}, got {height}x{width}"
            )
        maps = maps.astype(np.float32, copy=False)
        kh, kw = height // MAP_SIZE, width // MAP_SIZE
        if kh == 1 and kw == 1:
            return np.ascontiguousarray(maps)
        return maps.reshape(steps, channels, MAP_SIZE, kh, MAP_SIZE, kw).mean(axis=(3, 5), dtype=np.float32)

    # -- the batch ------------------------------------------------------------------------------

    @staticmethod
    def _check_batch_list(value: Any, name: str, batch_size: int | None = None) -> None:
        if isinstance(value, (str, bytes, Mapping)) or not isinstance(value, Sequence):
            raise TypeError(
                f"{name} must be a list with one entry per episode, got {_describe(value)}; wrap a single "
                f"episode as [{name.removesuffix('s')}]"
            )
        if batch_size is not None and len(value) != batch_size:
            raise ValueError(f"{name} has {len(value)} episodes but the batch has {batch_size}")

    def __call__(
        self,
        instructions: Sequence[str | Sequence[str]] | None = None,
        frames: Sequence[Sequence[Any]] | None = None,
        actions: Sequence[Sequence[str]] | None = None,
        objects: Sequence[Sequence[str | None]] | None = None,
        maps: Sequence[Any] | None = None,
        *,
        return_tensors: str | None = "pt",
        language_granularity: str | None = None,
    ) -> BatchFeature:
        """Process a batch of episodes (one list entry each) into padded model inputs."""
        given = {
            "instructions": instructions,
            "frames": frames,
            "actions": actions,
            "objects": objects,
            "maps": maps,
        }
        given = {name: value for name, value in given.items() if value is not None}
        if not given:
            raise ValueError("nothing to process: pass instructions, frames, actions, objects and/or maps")
        batch_size = None
        for name, value in given.items():
            self._check_batch_list(value, name, batch_size)
            batch_size = len(value) if batch_size is None else batch_size
        if not batch_size:
            raise ValueError(f"the batch is empty: {', '.join(given)} hold no episodes")
        data: dict[str, np.ndarray] = {}
        if instructions is not None:
            data.update(self._batch_text(instructions, self._granularity(language_granularity)))
        step_inputs = {"frames": self._frames_or_none(frames), "actions": actions, "objects": objects}
        step_inputs["maps"] = maps
        step_inputs = {k: v for k, v in step_inputs.items() if v is not None}
        if step_inputs:
            data.update(self._batch_steps(step_inputs, batch_size))
        return BatchFeature(data=data, tensor_type=return_tensors)

    @staticmethod
    def _frames_or_none(frames: Sequence[Any] | None) -> Sequence[Any] | None:
        """The frames of every episode, or None for data without pixels (every episode's frames empty)."""
        if frames is None:
            return None
        for i, episode in enumerate(frames):
            is_stack = isinstance(episode, (np.ndarray, torch.Tensor)) and episode.ndim == 4
            if isinstance(episode, (Image.Image, np.ndarray, torch.Tensor)) and not is_stack:
                raise TypeError(
                    f"frames[{i}] must be the list of frames of episode {i} (or a (T, H, W, 3) uint8 array), "
                    f"got a single {_describe(episode)}; for one episode pass frames=[[frame_0, frame_1, "
                    "...]]"
                )
        nonempty = [i for i, f in enumerate(frames) if f is not None and len(f) > 0]
        if not nonempty:
            return None
        if len(nonempty) != len(frames):
            empty = [i for i in range(len(frames)) if i not in nonempty]
            raise ValueError(
                f"frames are given for episodes {nonempty} but empty for episodes {empty}; give frames for "
                "every episode or for none"
            )
        return frames

    def _episode_steps(self, step_inputs: Mapping[str, Sequence[Any]], i: int) -> dict[str, np.ndarray]:
        """The per-step arrays of episode i (frames, action ids, object ids, pooled maps), equally long."""
        encoders = {
            "frames": lambda x: self.preprocess_images(list(x), where=f"frames[{i}]").numpy(),
            "actions": lambda x: np.asarray(self.encode_actions(x, f"actions[{i}]")),
            "objects": lambda x: np.asarray(self.encode_objects(x, f"objects[{i}]")),
            "maps": lambda x: self._pool_map(x, f"maps[{i}]"),
        }
        episode = {name: encoders[name](values[i]) for name, values in step_inputs.items()}
        counts = {name: len(value) for name, value in episode.items()}
        if len(set(counts.values())) > 1:
            detail = ", ".join(f"{name} has {n}" for name, n in counts.items())
            raise ValueError(f"episode {i}: the per-step inputs differ in length ({detail} steps)")
        return episode

    def _batch_steps(
        self, step_inputs: Mapping[str, Sequence[Any]], batch_size: int
    ) -> dict[str, np.ndarray]:
        """Pad the episodes' step arrays to (B, T, ...): action ids with pad, labels with IGNORE_INDEX."""
        episodes = [self._episode_steps(step_inputs, i) for i in range(batch_size)]
        lengths = np.asarray([len(next(iter(ep.values()))) for ep in episodes], dtype=np.int64)
        steps = int(lengths.max())
        if "maps" in step_inputs:
            channel_counts = {ep["maps"].shape[1] for ep in episodes}
            if len(channel_counts) > 1:
                detail = ", ".join(f"maps[{i}] has {ep['maps'].shape[1]}" for i, ep in enumerate(episodes))
                raise ValueError(f"maps of one batch must have the same number of channels ({detail})")

        def padded(name: str, fill: float, dtype: Any) -> np.ndarray:
            out = np.full((batch_size, steps, *episodes[0][name].shape[1:]), fill, dtype=dtype)
            for i, ep in enumerate(episodes):
                out[i, : lengths[i]] = ep[name]
            return out

        data: dict[str, np.ndarray] = {}
        if "frames" in step_inputs:
            data["pixel_values"] = padded("frames", 0, np.float32)
        if "actions" in step_inputs:
            data["action_ids"] = padded("actions", self._action_to_id[PAD_ACTION], np.int64)
            data["labels"] = padded("actions", IGNORE_INDEX, np.int64)
        if "objects" in step_inputs:
            data["object_labels"] = padded("objects", IGNORE_INDEX, np.int64)
        if "maps" in step_inputs:
            data["maps"] = padded("maps", 0, np.float32)
        data["step_mask"] = (np.arange(steps)[None, :] < lengths[:, None]).astype(np.int64)
        data["lengths"] = lengths
        return data

    @property
    def model_input_names(self) -> list[str]:
        """The keys `__call__` can return."""
        return [
            "input_ids",
            "text_attention_mask",
            "pixel_values",
            "action_ids",
            "labels",
            "object_labels",
            "maps",
            "step_mask",
            "lengths",
        ]


__all__ = [
    "ACTIONS",
    "ACTION_TO_ID",
    "API_TO_DISCRETE",
    "EXECUTABLE_ACTIONS",
    "GRANULARITIES",
    "IGNORE_INDEX",
    "INTERACTION_ACTIONS",
    "MAP_SIZE",
    "NO_OBJECT",
    "NUM_REAL_ACTIONS",
    "OBJECTS",
    "OBJECT_TO_ID",
    "PAD_ACTION",
    "PAD_ACTION_ID",
    "STOP_ACTION",
    "STOP_ACTION_ID",
    "LiamProcessor",
    "action_id",
    "build_clip_tokenizer",
    "clean_text",
    "object_id",
]
