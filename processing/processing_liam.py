"""LIAM processor and the ALFRED vocabularies (DESIGN section 6).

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

# --- Vocabularies (DESIGN 6.1, 6.2) -------------------------------------------------------------

#: The 14 action classes in the authors' order, so their checkpoints line up.
ACTIONS: tuple[str, ...] = (
    "LookDown_15",
    "LookUp_15",
    "RotateLeft_90",
    "RotateRight_90",
    "MoveAhead_25",
    "PickupObject",
    "PutObject",
    "SliceObject",
    "OpenObject",
    "CloseObject",
    "ToggleObjectOn",
    "ToggleObjectOff",
    "<<stop>>",
    "<<pad>>",
)
ACTION_TO_ID: dict[str, int] = {name: i for i, name in enumerate(ACTIONS)}
STOP_ACTION = "<<stop>>"
PAD_ACTION = "<<pad>>"
STOP_ACTION_ID = ACTION_TO_ID[STOP_ACTION]
PAD_ACTION_ID = ACTION_TO_ID[PAD_ACTION]
#: The 13 real classes that metrics average over (12 actions and stop; pad excluded).
NUM_REAL_ACTIONS = 13
#: Interaction actions (ids 5-11): the steps that carry an object.
INTERACTION_ACTIONS: frozenset[str] = frozenset(ACTIONS[5:12])

#: ALFRED api action name -> discrete name.
API_TO_DISCRETE: dict[str, str] = {
    "LookDown": "LookDown_15",
    "LookUp": "LookUp_15",
    "RotateLeft": "RotateLeft_90",
    "RotateRight": "RotateRight_90",
    "MoveAhead": "MoveAhead_25",
    **{name: name for name in ACTIONS[5:12]},
}

#: The 82 object classes, E.T.'s vocabulary and order ("NoObject" is E.T.'s "None").
OBJECTS: tuple[str, ...] = (
    "NoObject", "AlarmClock", "Apple", "ArmChair", "BaseballBat", "BasketBall", "Bathtub", "Bed", "Book",
    "Bowl", "Box", "Bread", "ButterKnife", "CD", "Cabinet", "Candle", "Cart", "CellPhone", "Cloth",
    "CoffeeMachine", "CoffeeTable", "CounterTop", "CreditCard", "Cup", "Desk", "DeskLamp", "DiningTable",
    "DishSponge", "Drawer", "Dresser", "Egg", "Faucet", "FloorLamp", "Fork", "Fridge", "GarbageCan",
    "Glassbottle", "HandTowel", "Kettle", "KeyChain", "Knife", "Ladle", "Laptop", "Lettuce", "Microwave",
    "Mug", "Newspaper", "Ottoman", "Pan", "Pen", "Pencil", "PepperShaker", "Pillow", "Plate", "Plunger",
    "Pot", "Potato", "RemoteControl", "Safe", "SaltShaker", "Shelf", "SideTable", "Sink", "SoapBar",
    "SoapBottle", "Sofa", "Spatula", "Spoon", "SprayBottle", "Statue", "StoveBurner", "TVStand",
    "TennisRacket", "TissueBox", "Toilet", "ToiletPaper", "ToiletPaperHanger", "Tomato", "Vase", "Watch",
    "WateringCan", "WineBottle",
)  # fmt: skip
OBJECT_TO_ID: dict[str, int] = {name: i for i, name in enumerate(OBJECTS)}
NO_OBJECT = "NoObject"


def action_id(name: str, where: str = "") -> int:
    """Id of an action given by its discrete (`LookDown_15`) or api (`LookDown`) name."""
    discrete = API_TO_DISCRETE.get(name, name)
    if discrete not in ACTION_TO_ID:
        place = f" in {where}" if where else ""
        raise ValueError(
            f"unknown action {name!r}{place}; expected one of {list(ACTIONS[:13])} "
            f"or an ALFRED api name {list(API_TO_DISCRETE)}"
        )
    return ACTION_TO_ID[discrete]


def object_id(name: str | None, where: str = "") -> int:
    """Id of an object class; `None` means no object."""
    if name is None:
        return OBJECT_TO_ID[NO_OBJECT]
    if name not in OBJECT_TO_ID:
        place = f" in {where}" if where else ""
        raise ValueError(
            f"unknown object class {name!r}{place}; expected one of the 82 classes of DESIGN 6.2"
        )
    return OBJECT_TO_ID[name]


# --- Processor ----------------------------------------------------------------------------------


#: Language granularities of DESIGN 1.2.
GRANULARITIES: tuple[str, ...] = ("word", "sentence", "token")
#: open_clip's default preprocessing (OpenAI CLIP statistics).
OPENAI_CLIP_MEAN: tuple[float, float, float] = (0.48145466, 0.4578275, 0.40821073)
OPENAI_CLIP_STD: tuple[float, float, float] = (0.26862954, 0.26130258, 0.27577711)
MAP_SIZE = 60
IGNORE_INDEX = -100

_SENTENCE_BOUNDARY = re.compile(r"(?<=[.!?])\s+")


def clean_text(text: str) -> str:
    """Clean text exactly as open_clip's default CLIP tokenizer does (ftfy, HTML unescape, white space, lower)."""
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


def _describe(value: Any) -> str:
    if isinstance(value, (np.ndarray, torch.Tensor)):
        return f"{type(value).__name__} of shape {tuple(value.shape)} and dtype {value.dtype}"
    return type(value).__name__


class LiamProcessor(ProcessorMixin):
    """Turns ALFRED episodes into LIAM model inputs (DESIGN 3).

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
        **kwargs: Any,
    ) -> None:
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
    ) -> LiamProcessor:
        """Build offline from an open_clip model name (or its config dict); `pretrained` (a tag) only
        selects that tag's image statistics, nothing is downloaded."""
        if clip_model_config is None:
            import open_clip

            clip_model_config = open_clip.get_model_config(name)
            if clip_model_config is None:
                raise ValueError(
                    f"unknown open_clip model name {name!r}; pass clip_model_config (an open_clip model config "
                    "dict) or one of open_clip.list_models()"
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
            **image_preprocess_settings(clip_model_config, name, pretrained),
        )

    @classmethod
    def from_config(cls, config: Any) -> LiamProcessor:
        """Build the processor that matches a `LiamConfig`: its backbone config (with the pretrained tag's
        image statistics), language granularity and map channels (None when `use_map` is off)."""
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
        )

    def save_pretrained(self, save_directory: Any, push_to_hub: bool = False, **kwargs: Any) -> Any:
        """Save tokenizer and settings; the tokenizer is saved without the truncation state of the last
        call, so saving is deterministic."""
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
        """A batch of instructions: `input_ids` (B, L, context_length) with all-zero padding rows, and
        `text_attention_mask` (B, L)."""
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
        """CLIP-preprocess frames (PIL or HxWx3 uint8): FloatTensor (N, 3, S, S), as open_clip's preprocess."""
        if isinstance(frames, Image.Image) or (
            isinstance(frames, (np.ndarray, torch.Tensor)) and frames.ndim != 4
        ):
            raise TypeError(
                f"{where} must be a list of frames (or a (N, H, W, 3) uint8 array), got {_describe(frames)}"
            )
        pils = [self._to_pil(f, f"{where}[{i}]") for i, f in enumerate(frames)]
        if not pils:
            size = self.image_size if isinstance(self.image_size, list) else [self.image_size] * 2
            return torch.zeros((0, 3, *size), dtype=torch.float32)
        transform = self.image_transform
        steps = list(getattr(transform, "transforms", []))
        if [type(step).__name__ for step in steps[-2:]] == ["MaybeToTensor", "Normalize"]:
            # Fast path, same arithmetic as open_clip's ToTensor + Normalize but on the whole batch at once:
            # the PIL steps (resize, crop, RGB) per frame, then uint8 -> float / 255, (x - mean) / std.
            pil_steps = steps[:-2]
            arrays = []
            for img in pils:
                for step in pil_steps:
                    img = step(img)
                arrays.append(np.asarray(img, dtype=np.uint8))
            x = torch.from_numpy(np.stack(arrays)).permute(0, 3, 1, 2).to(torch.float32).div(255)
            mean = torch.as_tensor(steps[-1].mean, dtype=torch.float32)[None, :, None, None]
            std = torch.as_tensor(steps[-1].std, dtype=torch.float32)[None, :, None, None]
            return x.sub_(mean).div_(std).contiguous()
        return torch.stack([transform(img) for img in pils]).to(torch.float32)

    # -- actions, objects, maps -------------------------------------------------------------------

    @staticmethod
    def encode_actions(actions: Sequence[str], where: str = "actions") -> list[int]:
        """Action ids (DESIGN 6.1) of ALFRED api or discrete names; unknown names raise naming the step."""
        if isinstance(actions, str):
            raise TypeError(f"{where} must be a list of action names, got the string {actions!r}")
        ids = []
        for t, name in enumerate(actions):
            if name == PAD_ACTION:
                raise ValueError(f"{where}, step {t}: {PAD_ACTION!r} is padding, not an action")
            if not isinstance(name, str):
                raise TypeError(f"{where}, step {t}: expected an action name, got {name!r}")
            ids.append(action_id(name, f"{where}, step {t}"))
        return ids

    @staticmethod
    def encode_objects(objects: Sequence[str | None], where: str = "objects") -> list[int]:
        """Object ids (DESIGN 6.2); None is NoObject and an ALFRED object id counts by its class."""
        if isinstance(objects, str):
            raise TypeError(f"{where} must be a list of object classes, got the string {objects!r}")
        ids = []
        for t, name in enumerate(objects):
            if name is not None and not isinstance(name, str):
                raise TypeError(f"{where}, step {t}: expected an object class or None, got {name!r}")
            if isinstance(name, str) and "|" in name:
                name = name.split("|", 1)[0]
            ids.append(object_id(name, f"{where}, step {t}"))
        return ids

    @staticmethod
    def decode_actions(ids: Sequence[int] | torch.Tensor) -> list[str]:
        """Action names of ids."""
        ids = ids.tolist() if isinstance(ids, (torch.Tensor, np.ndarray)) else ids
        return [ACTIONS[int(i)] for i in ids]

    @staticmethod
    def decode_objects(ids: Sequence[int] | torch.Tensor) -> list[str]:
        """Object class names of ids."""
        ids = ids.tolist() if isinstance(ids, (torch.Tensor, np.ndarray)) else ids
        return [OBJECTS[int(i)] for i in ids]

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
                f"{where}: expected {self.map_channels} map channels in dim 1 of (T, C, H, W), "
                f"got shape {tuple(maps.shape)}{hint}"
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
                f"{name} must be a list with one entry per episode, got {_describe(value)}; "
                f"wrap a single episode as [{name.removesuffix('s')}]"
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
            name: value
            for name, value in (
                ("instructions", instructions),
                ("frames", frames),
                ("actions", actions),
                ("objects", objects),
                ("maps", maps),
            )
            if value is not None
        }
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

        # Per-episode step inputs.
        if frames is not None:
            nonempty = [i for i, f in enumerate(frames) if f is not None and len(f) > 0]
            if not nonempty:
                frames = None  # data without pixels
            elif len(nonempty) != batch_size:
                empty = [i for i in range(batch_size) if i not in nonempty]
                raise ValueError(
                    f"frames are given for episodes {nonempty} but empty for episodes {empty}; "
                    "give frames for every episode or for none"
                )
        step_inputs = {"frames": frames, "actions": actions, "objects": objects, "maps": maps}
        step_inputs = {k: v for k, v in step_inputs.items() if v is not None}
        if not step_inputs:
            return BatchFeature(data=data, tensor_type=return_tensors)

        per_episode: list[dict[str, Any]] = []
        lengths = np.zeros(batch_size, dtype=np.int64)
        for i in range(batch_size):
            episode: dict[str, Any] = {}
            if "frames" in step_inputs:
                ep_frames = step_inputs["frames"][i]
                is_stack = isinstance(ep_frames, (np.ndarray, torch.Tensor)) and ep_frames.ndim == 4
                if isinstance(ep_frames, (Image.Image, np.ndarray, torch.Tensor)) and not is_stack:
                    raise TypeError(
                        f"frames[{i}] must be the list of frames of episode {i} (or a (T, H, W, 3) uint8 array), "
                        f"got a single {_describe(ep_frames)}"
                    )
                episode["frames"] = self.preprocess_images(list(ep_frames), where=f"frames[{i}]").numpy()
            if "actions" in step_inputs:
                episode["actions"] = np.asarray(
                    self.encode_actions(step_inputs["actions"][i], f"actions[{i}]")
                )
            if "objects" in step_inputs:
                episode["objects"] = np.asarray(
                    self.encode_objects(step_inputs["objects"][i], f"objects[{i}]")
                )
            if "maps" in step_inputs:
                episode["maps"] = self._pool_map(step_inputs["maps"][i], f"maps[{i}]")
            counts = {name: len(value) for name, value in episode.items()}
            if len(set(counts.values())) > 1:
                detail = ", ".join(f"{name} has {n}" for name, n in counts.items())
                raise ValueError(f"episode {i}: the per-step inputs differ in length ({detail} steps)")
            lengths[i] = next(iter(counts.values()))
            per_episode.append(episode)

        steps = int(lengths.max()) if batch_size else 0
        step_mask = (np.arange(steps)[None, :] < lengths[:, None]).astype(np.int64)
        if "frames" in step_inputs:
            shape = per_episode[0]["frames"].shape[1:]
            pixel_values = np.zeros((batch_size, steps, *shape), dtype=np.float32)
            for i, ep in enumerate(per_episode):
                pixel_values[i, : lengths[i]] = ep["frames"]
            data["pixel_values"] = pixel_values
        if "actions" in step_inputs:
            action_ids = np.full((batch_size, steps), PAD_ACTION_ID, dtype=np.int64)
            labels = np.full((batch_size, steps), IGNORE_INDEX, dtype=np.int64)
            for i, ep in enumerate(per_episode):
                action_ids[i, : lengths[i]] = ep["actions"]
                labels[i, : lengths[i]] = ep["actions"]
            data["action_ids"] = action_ids
            data["labels"] = labels
        if "objects" in step_inputs:
            object_labels = np.full((batch_size, steps), IGNORE_INDEX, dtype=np.int64)
            for i, ep in enumerate(per_episode):
                object_labels[i, : lengths[i]] = ep["objects"]
            data["object_labels"] = object_labels
        if "maps" in step_inputs:
            channel_counts = {ep["maps"].shape[1] for ep in per_episode}
            if len(channel_counts) > 1:
                detail = ", ".join(f"maps[{i}] has {ep['maps'].shape[1]}" for i, ep in enumerate(per_episode))
                raise ValueError(f"maps of one batch must have the same number of channels ({detail})")
            channels = channel_counts.pop()
            pooled = np.zeros((batch_size, steps, channels, MAP_SIZE, MAP_SIZE), dtype=np.float32)
            for i, ep in enumerate(per_episode):
                pooled[i, : lengths[i]] = ep["maps"]
            data["maps"] = pooled
        data["step_mask"] = step_mask
        data["lengths"] = lengths
        return BatchFeature(data=data, tensor_type=return_tensors)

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
    "GRANULARITIES",
    "INTERACTION_ACTIONS",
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
