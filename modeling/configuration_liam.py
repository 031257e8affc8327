"""LIAM configuration (docs/design.md, sections 1 and 3).

Copied beside saved weights as remote code: imports only transformers, open_clip, the standard library and
the vocabularies beside it.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from typing import Any

from transformers import PretrainedConfig

from .vocabulary_liam import (
    INTERACTION_ACTIONS,
    LANGUAGE_GRANULARITIES,
    NO_OBJECT,
    PAD_ACTION,
    STOP_ACTION,
    checked_vocabularies,
)

OBJECT_LOSS_STEPS = ("interaction", "all")
PRETRAINING_STAGES = ("image-action", "triple")


def lookup_open_clip_config(name: str) -> dict[str, Any]:
    """The open_clip model config dict shipped for `name` (a deep copy); clear error when unknown."""
    import open_clip

    cfg = open_clip.get_model_config(name)
    if cfg is None:
        raise ValueError(
            f"clip_model_name={name!r} is not an open_clip model config; pass clip_model_config=<dict> or "
            "one of open_clip.list_models() (e.g. 'ViT-B-32', 'RN50', 'MobileCLIP2-S0')"
        )
    return copy.deepcopy(cfg)


#: numeric fields -> (lowest, highest, lowest excluded); a config.json outside them is refused when read
VALUE_RANGES: dict[str, tuple[float | None, float | None, bool]] = {
    **dict.fromkeys(
        (
            "hidden_size",
            "num_hidden_layers",
            "num_attention_heads",
            "intermediate_size",
            "adapter_hidden_size",
            "map_channels",
            "map_size",
            "max_position_embeddings",
        ),
        (1, None, False),
    ),
    **dict.fromkeys(("dropout", "attention_dropout", "adapter_dropout"), (0.0, 1.0, False)),
    **dict.fromkeys(("object_loss_weight", "progress_loss_weight", "initializer_range"), (0.0, None, False)),
    **dict.fromkeys(
        ("temperature_init", "temperature_min", "temperature_max", "layer_norm_eps"), (0.0, None, True)
    ),
}


def _check_ranges(values: dict[str, Any]) -> None:
    """Every numeric field within VALUE_RANGES (finite, of the right kind).

    Also the temperature inside its clamp.
    """
    import math

    for name, (low, high, open_low) in VALUE_RANGES.items():
        v = values[name]
        ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
        ok = ok and (low is None or (v > low if open_low else v >= low)) and (high is None or v <= high)
        if not ok or (isinstance(low, int) and not isinstance(v, int)):
            kind = "an integer" if isinstance(low, int) else "a finite number"
            bound = f"{'>' if open_low else '>='} {low}" + (f" and <= {high}" if high is not None else "")
            raise ValueError(f"LiamConfig {name} must be {kind} {bound}; got {v!r}")
    if not values["temperature_min"] <= values["temperature_init"] <= values["temperature_max"]:
        raise ValueError("LiamConfig needs temperature_min <= temperature_init <= temperature_max")


class LiamConfig(PretrainedConfig):
    r"""Configuration of the LIAM models.

    The defaults are the paper's. `clip_model_config` is the open_clip model config dict (looked up from
    `clip_model_name` when None) and is saved with the model, so the architecture rebuilds offline.

    Args: clip_model_name: open_clip model name (informative once `clip_model_config` is set).
        clip_model_config: open_clip model config dict (`embed_dim`, `vision_cfg`, `text_cfg`, ...).
        clip_pretrained: the open_clip pretrained tag or checkpoint file the CLIP weights came from (recorded
        only; nothing is downloaded by the config or the model constructor). clip_preprocess_cfg: image
        preprocessing of the pretrained tag (`size`, `mean`, `std`, ...), if any. hidden_size,
        num_hidden_layers, num_attention_heads, intermediate_size: the fusion Transformer. hidden_act:
        feed-forward activation of the fusion Transformer ("relu" as torch's / E.T.'s encoder). dropout:
        dropout of the fusion Transformer (residual branches, feed-forward) and of its input.
        attention_dropout: dropout on the attention weights. adapter_hidden_size, adapter_dropout: the
        adapter's bottleneck branch (256, 0.5). use_map, map_channels, map_size: semantic-map input (C x 60 x
        60). use_images: False replaces every frame feature by one learned vector (data without pixels).
        use_language: False ignores any language input (the actions-only ablation). language_granularity:
        "word", "sentence" or "token" (docs/design.md, section 1.2). num_input_actions: how many previous
        action tokens a step attends to (0 = all). object_loss_weight, progress_loss_weight: loss weights (0.1
        each). object_loss_steps: "interaction" (E.T., default) or "all" (also NoObject steps).
        pretraining_stage: "image-action" (stage 1) or "triple" (stage 2). triple_alpha: stage-2 weight of the
        image-action loss, `L = (1 - a) L_TI + a L_IA`. temperature_init, temperature_min, temperature_max:
        the image-action temperature and its clamp. freeze_clip: keep the CLIP towers frozen (and in eval
        mode) in LiamForActionPrediction. action_names: the action vocabulary (ids are positions), ending with
        `<<stop>>`, then `<<pad>>`; ALFRED's 14 actions by default. `id2label` / `label2id` are these names.
        object_names: the object vocabulary, starting with `NoObject`; E.T.'s 82 classes by default.
        interaction_actions: the actions that act on an object (the object loss counts their steps); ALFRED's
        seven by default. max_position_embeddings: length of the sinusoidal position table (E.T.: 1250).
    """

    model_type = "liam"

    def __init__(
        self,
        clip_model_name: str = "ViT-B-32",
        clip_model_config: dict[str, Any] | None = None,
        clip_pretrained: str | None = None,
        clip_preprocess_cfg: dict[str, Any] | None = None,
        hidden_size: int = 768,
        num_hidden_layers: int = 2,
        num_attention_heads: int = 8,
        intermediate_size: int = 768,
        hidden_act: str = "relu",
        dropout: float = 0.1,
        attention_dropout: float = 0.1,
        adapter_hidden_size: int = 256,
        adapter_dropout: float = 0.5,
        use_map: bool = True,
        map_channels: int = 4,
        map_size: int = 60,
        use_images: bool = True,
        use_language: bool = True,
        language_granularity: str = "word",
        num_input_actions: int = 1,
        object_loss_weight: float = 0.1,
        progress_loss_weight: float = 0.1,
        object_loss_steps: str = "interaction",
        pretraining_stage: str = "image-action",
        triple_alpha: float = 0.8,
        temperature_init: float = 0.07,
        temperature_min: float = 0.01,
        temperature_max: float = 100.0,
        freeze_clip: bool = True,
        action_names: Sequence[str] | None = None,
        object_names: Sequence[str] | None = None,
        interaction_actions: Sequence[str] | None = None,
        max_position_embeddings: int = 1250,
        layer_norm_eps: float = 1e-5,
        initializer_range: float = 0.02,
        tie_word_embeddings: bool = True,
        **kwargs: Any,
    ) -> None:
        if clip_model_config is None:
            clip_model_config = lookup_open_clip_config(clip_model_name)
        _check_settings(clip_model_config, language_granularity, object_loss_steps, pretraining_stage)
        _check_ranges(locals())
        _check_sizes(hidden_size, num_attention_heads, num_input_actions, triple_alpha)
        self.clip_model_name, self.clip_pretrained = clip_model_name, clip_pretrained
        self.clip_model_config = copy.deepcopy(clip_model_config)
        self.clip_preprocess_cfg = copy.deepcopy(clip_preprocess_cfg)
        # the fusion Transformer
        self.hidden_size, self.num_hidden_layers = hidden_size, num_hidden_layers
        self.num_attention_heads, self.intermediate_size = num_attention_heads, intermediate_size
        self.hidden_act, self.dropout, self.attention_dropout = hidden_act, dropout, attention_dropout
        self.adapter_hidden_size, self.adapter_dropout = adapter_hidden_size, adapter_dropout
        self.layer_norm_eps, self.initializer_range = layer_norm_eps, initializer_range
        self.max_position_embeddings = max_position_embeddings
        # inputs
        self.use_map, self.map_channels, self.map_size = use_map, map_channels, map_size
        self.use_images, self.language_granularity = use_images, language_granularity
        self.use_language = use_language
        self.num_input_actions = num_input_actions
        # losses and pre-training
        self.object_loss_weight, self.progress_loss_weight = object_loss_weight, progress_loss_weight
        self.object_loss_steps, self.pretraining_stage = object_loss_steps, pretraining_stage
        self.triple_alpha, self.temperature_init = triple_alpha, temperature_init
        self.temperature_min, self.temperature_max = temperature_min, temperature_max
        self.freeze_clip = freeze_clip
        self.action_names, self.object_names, self.interaction_actions = _vocabularies(
            action_names, object_names, interaction_actions, kwargs
        )
        kwargs["id2label"] = dict(enumerate(self.action_names))
        kwargs["label2id"] = {name: i for i, name in enumerate(self.action_names)}
        super().__init__(tie_word_embeddings=tie_word_embeddings, **kwargs)

    # --- vocabularies: every count and special id comes from the names ---------------------------

    @property
    def num_actions(self) -> int:
        """Size of the action vocabulary (real actions and pad)."""
        return len(self.action_names)

    @property
    def num_real_actions(self) -> int:
        """The actions a model may predict: all but pad (the executable actions and stop)."""
        return len(self.action_names) - 1

    @property
    def pad_action_id(self) -> int:
        """Id of `<<pad>>`, the last action id (the action input of padded steps)."""
        return self.action_names.index(PAD_ACTION)

    @property
    def stop_action_id(self) -> int:
        """Id of `<<stop>>`, the end of an episode."""
        return self.action_names.index(STOP_ACTION)

    @property
    def interaction_action_ids(self) -> tuple[int, ...]:
        """Ids of the interaction actions (the steps that carry an object)."""
        return tuple(self.action_names.index(name) for name in self.interaction_actions)

    @property
    def num_objects(self) -> int:
        """Size of the object vocabulary."""
        return len(self.object_names)

    @property
    def no_object_id(self) -> int:
        """Id of `NoObject` (steps without an object)."""
        return self.object_names.index(NO_OBJECT)

    # --- the backbone's shapes -------------------------------------------------------------------

    @property
    def clip_embed_dim(self) -> int:
        """Width of the CLIP joint embedding space (the adapters' input)."""
        return int(self.clip_model_config["embed_dim"])

    @property
    def image_size(self) -> int:
        """Square input resolution of the CLIP image tower."""
        size = self.clip_model_config["vision_cfg"].get("image_size", 224)
        if isinstance(size, (list, tuple)):
            if len(set(size)) != 1:
                raise ValueError(f"non-square CLIP image_size {size} is not supported")
            size = size[0]
        return int(size)

    @property
    def context_length(self) -> int:
        """Token length of one CLIP text row (77)."""
        text_cfg = self.clip_model_config.get("text_cfg") or {}
        return int(text_cfg.get("context_length", 77))


#: Keys of configs saved before the vocabularies were named: each must agree with the names.
_LEGACY_VOCABULARY_KEYS = {
    "num_actions": lambda actions, objects: len(actions),
    "pad_action_id": lambda actions, objects: actions.index(PAD_ACTION),
    "stop_action_id": lambda actions, objects: actions.index(STOP_ACTION),
    "num_objects": lambda actions, objects: len(objects),
}


def _vocabularies(
    action_names: Sequence[str] | None,
    object_names: Sequence[str] | None,
    interaction_actions: Sequence[str] | None,
    kwargs: dict[str, Any],
) -> tuple[list[str], list[str], list[str]]:
    """The checked vocabularies of a config.

    Pops and checks `id2label` / `label2id` and the counts of older saved configs from `kwargs`, so a
    config.json that disagrees with its own names fails here.
    """
    id2label = kwargs.pop("id2label", None)
    label2id = kwargs.pop("label2id", None)
    if action_names is None and id2label:
        action_names = [id2label[key] for key in sorted(id2label, key=int)]
    actions, objects = checked_vocabularies(action_names, object_names, "LiamConfig")
    if interaction_actions is None:
        interaction_actions = [name for name in INTERACTION_ACTIONS if name in actions]
    interactions = list(interaction_actions)
    unknown = [name for name in interactions if name not in actions]
    if unknown:
        raise ValueError(f"LiamConfig: interaction_actions {unknown} are not in action_names {actions}")
    if id2label and {int(k): v for k, v in id2label.items()} != dict(enumerate(actions)):
        raise ValueError(f"LiamConfig: id2label {id2label} disagrees with action_names {actions}")
    if label2id and {k: int(v) for k, v in label2id.items()} != {n: i for i, n in enumerate(actions)}:
        raise ValueError(f"LiamConfig: label2id {label2id} disagrees with action_names {actions}")
    for key, derive in _LEGACY_VOCABULARY_KEYS.items():
        if key in kwargs and int(kwargs.pop(key)) != derive(actions, objects):
            raise ValueError(
                f"LiamConfig: {key} disagrees with the vocabularies ({derive(actions, objects)} from "
                f"{len(actions)} action_names and {len(objects)} object_names)"
            )
    return actions, objects, interactions


def _check_settings(
    clip_model_config: Any, language_granularity: str, object_loss_steps: str, pretraining_stage: str
) -> None:
    """Raise on a setting that is not one of its choices, naming it and what is expected."""
    if not isinstance(clip_model_config, dict) or "vision_cfg" not in clip_model_config:
        raise ValueError(
            "clip_model_config must be an open_clip model config dict with 'embed_dim', 'vision_cfg' and "
            f"'text_cfg'; got {type(clip_model_config).__name__}"
        )
    if language_granularity not in LANGUAGE_GRANULARITIES:
        raise ValueError(
            f"language_granularity={language_granularity!r}; expected one of {LANGUAGE_GRANULARITIES}"
        )
    if object_loss_steps not in OBJECT_LOSS_STEPS:
        raise ValueError(f"object_loss_steps={object_loss_steps!r}; expected one of {OBJECT_LOSS_STEPS}")
    if pretraining_stage not in PRETRAINING_STAGES:
        raise ValueError(f"pretraining_stage={pretraining_stage!r}; expected one of {PRETRAINING_STAGES}")


def _check_sizes(
    hidden_size: int, num_attention_heads: int, num_input_actions: int, triple_alpha: float
) -> None:
    """Raise on a size or weight outside its range, naming it and what is expected."""
    if hidden_size % num_attention_heads != 0:
        raise ValueError(
            f"hidden_size ({hidden_size}) must be a multiple of num_attention_heads ({num_attention_heads})"
        )
    if num_input_actions < 0:
        raise ValueError(
            f"num_input_actions must be >= 0 (0 = all previous actions); got {num_input_actions}"
        )
    if not 0.0 <= triple_alpha <= 1.0:
        raise ValueError(f"triple_alpha must be in [0, 1]; got {triple_alpha}")
