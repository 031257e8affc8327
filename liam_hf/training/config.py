"""Run configurations for every `liam` command, loaded from files under `configs/` plus overrides.

One dataclass per command. A config file (YAML or JSON) sets fields of that dataclass; `base:` names
another file (relative to this one) whose fields are read first. Command-line options override the file.
Unknown keys and values of the wrong type are errors raised before anything runs (DESIGN 5.1).
The `model` field is a dict of `LiamConfig` overrides; its keys are checked against `LiamConfig` too.
"""

# ruff: noqa: RUF009  (`_help` is dataclasses.field with a help text; ruff cannot see that)
from __future__ import annotations

import dataclasses
import json
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Union, get_args, get_origin

import yaml

STAGES = ("image-action", "triple", "train")

#: The authors' settings per stage (DESIGN 5.1); a config file or an option overrides them.
STAGE_DEFAULTS: dict[str, dict[str, Any]] = {
    "image-action": {
        "learning_rate": 5e-4,
        "min_learning_rate": 0.0,
        "weight_decay": 0.2,
        "batch_size": 64,
        "num_epochs": 10,
    },
    "triple": {
        "learning_rate": 5e-4,
        "min_learning_rate": 0.0,
        "weight_decay": 0.2,
        "batch_size": 3,
        "num_epochs": 10,
    },
    "train": {
        "learning_rate": 1e-4,
        "min_learning_rate": 1e-5,
        "weight_decay": 0.01,
        "batch_size": 16,
        "num_epochs": 21,
    },
}


class ConfigError(ValueError):
    """A config file or option that cannot be used (unknown key, wrong type, bad value)."""


class DataError(ValueError):
    """A dataset that cannot be used (empty, no actions, no frames where frames are needed)."""


def _help(text: str, **kw: Any) -> Any:
    """A dataclass field carrying its help text (shown by `liam <command> --help`)."""
    return field(metadata={"help": text}, **kw)


@dataclass
class TrainConfig:
    """`liam pretrain --stage image-action|triple` and `liam train` (DESIGN 5.1)."""

    stage: Literal["image-action", "triple", "train"] = _help("training stage", default="train")
    data_source: str | None = _help(
        "ALFRED json_2.1.0 folder, Parquet folder or Hub dataset id", default=None
    )
    output_dir: str = _help("run folder: checkpoints, logs, final model", default="outputs/run")
    train_split: str = _help("split to train on", default="train")
    annotations: Literal["all", "first"] = _help(
        "rows per trial: every annotation or the first", default="all"
    )
    max_episodes: int | None = _help("use at most this many rows (quick runs)", default=None)
    max_frames: int | None = _help("cap episodes at this many steps (None: no cap)", default=None)
    streaming: bool = _help("stream the dataset (IterableDataset) instead of loading it", default=False)
    num_workers: int = _help("DataLoader worker processes", default=0)
    map_object_classes: list[str] = _help("object classes added as map channels", default_factory=list)
    model: dict[str, Any] = _help("LiamConfig overrides, e.g. clip_model_name, use_map", default_factory=dict)
    init_from: str | None = _help(
        "start from this model folder (a pre-training output for `train`; a pre-training output to "
        "continue for `pretrain`)",
        default=None,
    )
    feature_cache: str | None = _help(
        "feature-cache folder for frozen CLIP in `train` (default: <output_dir>/feature_cache, used when its "
        "fingerprint matches)",
        default=None,
    )
    use_feature_cache: Literal["auto", "always", "never"] = _help(
        "auto: build/use the cache when CLIP is frozen; always: error if it cannot be used", default="auto"
    )
    batch_size: int | None = _help(
        "per-process micro-batch (pairs for image-action, episodes otherwise)", default=None
    )
    gradient_accumulation_steps: int = _help("micro-batches per optimisation step", default=1)
    learning_rate: float | None = _help("peak AdamW learning rate", default=None)
    min_learning_rate: float | None = _help("learning rate at the end of the cosine schedule", default=None)
    weight_decay: float | None = _help("AdamW weight decay", default=None)
    adam_beta1: float = _help("AdamW beta1", default=0.9)
    adam_beta2: float = _help("AdamW beta2", default=0.999)
    adam_epsilon: float = _help("AdamW epsilon", default=1e-8)
    warmup_steps: int = _help("linear warm-up steps before the cosine decay", default=0)
    max_grad_norm: float | None = _help("clip gradients to this norm (None: no clipping)", default=1.0)
    num_epochs: int | None = _help("epochs (ignored when max_steps is set)", default=None)
    max_steps: int | None = _help("optimisation steps in total (overrides num_epochs)", default=None)
    mixed_precision: Literal["no", "bf16", "fp16"] = _help(
        "autocast precision (bf16 is fast on AMX CPUs)", default="bf16"
    )
    seed: int = _help("random seed (data order, dropout, init)", default=0)
    save_steps: int = _help("write a checkpoint every N optimisation steps (0: only at the end)", default=500)
    save_total_limit: int | None = _help("keep at most this many checkpoints", default=2)
    logging_steps: int = _help("log loss / learning rate every N optimisation steps", default=10)
    log_with: Literal["tensorboard", "none"] = _help("experiment tracker", default="tensorboard")
    progress_bar: bool = _help("show a tqdm bar with loss and throughput", default=True)
    resume: str | None = _help("resume from a checkpoint folder, or 'latest' in output_dir", default=None)
    stop_after_steps: int | None = _help(
        "stop (after checkpointing) once this many steps are done, leaving the schedule as for max_steps; "
        "for interrupted-run tests",
        default=None,
    )

    def resolved(self) -> TrainConfig:
        """A copy with the stage defaults filled in where a field is None."""
        out = dataclasses.replace(
            self, model=dict(self.model), map_object_classes=list(self.map_object_classes)
        )
        for key, value in STAGE_DEFAULTS[self.stage].items():
            if getattr(out, key) is None:
                setattr(out, key, value)
        return out


@dataclass
class EvalConfig:
    """`liam evaluate`: teacher-forced metrics, baselines and (for pre-training models) Table 1 accuracies."""

    model_path: str | None = _help("saved model folder (train or pretrain output)", default=None)
    data_source: str | None = _help(
        "ALFRED json_2.1.0 folder, Parquet folder or Hub dataset id", default=None
    )
    splits: list[str] = _help("splits to evaluate", default_factory=lambda: ["valid_seen", "valid_unseen"])
    train_split: str = _help("split the action-history baselines are fitted on", default="train")
    annotations: Literal["all", "first"] = _help(
        "rows per trial (DESIGN 5.3: one per trial)", default="first"
    )
    max_episodes: int | None = _help("evaluate at most this many rows per split", default=None)
    max_train_episodes: int | None = _help("fit the baselines on at most this many train rows", default=None)
    output_dir: str = _help(
        "where results.json, results.md and the confusion matrices go", default="outputs/eval"
    )
    batch_size: int = _help("episodes per forward pass", default=8)
    mixed_precision: Literal["no", "bf16", "fp16"] = _help("autocast precision", default="bf16")
    baseline_orders: list[int] = _help(
        "history lengths of the action-history baselines (1 = bigram)", default_factory=lambda: [1, 3, 5]
    )
    map_object_classes: list[str] | None = _help(
        "object map channels (None: as saved with the model's training config)", default=None
    )
    max_frames: int | None = _help("cap episodes at this many steps", default=None)
    pairs_per_batch: int = _help("I2A matching: pairs per batch (Table 1: 64)", default=64)
    episodes_per_batch: int = _help("T2I matching: episodes per batch (Table 1: 3)", default=3)
    matching_max_frames: int = _help("T2I matching: frames per episode at most (Table 1: 21)", default=21)
    confusion_matrix: bool = _help("write a confusion-matrix PNG per split", default=True)
    seed: int = _help("seed for the matching batches' order", default=0)


@dataclass
class PredictConfig:
    """`liam predict`: roll the agent out on episodes without a plan, its own actions fed back."""

    model_path: str | None = _help("saved LiamForActionPrediction folder", default=None)
    data_source: str | None = _help(
        "ALFRED json_2.1.0 folder, Parquet folder or Hub dataset id", default=None
    )
    split: str = _help("split to predict", default="tests_seen")
    annotations: Literal["all", "first"] = _help("rows per trial", default="first")
    max_episodes: int | None = _help("predict at most this many rows", default=None)
    max_steps: int = _help("stop an episode after this many actions", default=200)
    output: str = _help("JSON file: {task_id: [action, ...]}", default="outputs/predictions.json")
    map_object_classes: list[str] | None = _help(
        "object map channels (None: as saved with the model)", default=None
    )


@dataclass
class PushConfig:
    """`liam push`: model, processor and a model card with the results table to a Hub repo."""

    model_path: str | None = _help("saved model folder", default=None)
    repo_id: str | None = _help("Hub repository id, e.g. user/liam-vit-b-32", default=None)
    results: str | None = _help(
        "results.json from `liam evaluate` (its table goes into the card)", default=None
    )
    dry_run: bool = _help("write the folder that would be uploaded instead of uploading", default=False)
    dry_run_dir: str = _help("where --dry-run writes the folder", default="outputs/push")
    private: bool = _help("create the repository as private", default=False)
    commit_message: str = _help("commit message", default="Upload LIAM")


@dataclass
class DemoConfig:
    """`liam demo`: the whole pipeline offline on synthetic data with a small CLIP (DESIGN 5.2)."""

    out: str = _help("demo folder (data, runs, results)", default="demo_out")
    num_train: int = _help("synthetic training trajectories", default=320)
    num_valid: int = _help("synthetic trajectories per validation split", default=40)
    seed: int = _help("seed for data and training", default=0)
    num_floor_plans: int = _help("synthetic floor plans of train / valid_seen", default=24)
    image_action_steps: int = _help("image-action pre-training steps (64 pairs each)", default=200)
    triple_steps: int = _help("triple pre-training steps (3 episodes each)", default=200)
    train_steps: int = _help("end-to-end optimisation steps", default=2000)
    train_batch_size: int = _help("end-to-end episodes per batch", default=8)
    train_learning_rate: float = _help("end-to-end peak learning rate (cosine to a tenth)", default=1e-3)
    use_map: bool = _help(
        "give the end-to-end model the semantic maps (slower: a conv over 60x60 per step)", default=False
    )
    mixed_precision: Literal["no", "bf16", "fp16"] = _help("autocast precision", default="bf16")
    progress_bar: bool = _help("show progress bars", default=True)


CONFIG_CLASSES: dict[str, type] = {
    "train": TrainConfig,
    "pretrain": TrainConfig,
    "evaluate": EvalConfig,
    "predict": PredictConfig,
    "push": PushConfig,
    "demo": DemoConfig,
}


# --- type checking -------------------------------------------------------------------------------------


def _type_name(tp: Any) -> str:
    origin = get_origin(tp)
    if origin is Literal:
        return " | ".join(repr(a) for a in get_args(tp))
    if origin in (Union, types.UnionType):
        return " | ".join(_type_name(a) for a in get_args(tp))
    if origin is list:
        (inner,) = get_args(tp) or (Any,)
        return f"list[{_type_name(inner)}]"
    if origin is dict:
        return "mapping"
    return getattr(tp, "__name__", str(tp))


def check_type(value: Any, tp: Any) -> bool:
    """Whether `value` fits the annotation `tp` (ints count as floats; bools never count as ints)."""
    origin = get_origin(tp)
    if tp is Any:
        return True
    if origin is Literal:
        return value in get_args(tp)
    if origin in (Union, types.UnionType):
        return any(check_type(value, a) for a in get_args(tp))
    if tp is type(None):
        return value is None
    if origin is list:
        (inner,) = get_args(tp) or (Any,)
        return isinstance(value, (list, tuple)) and all(check_type(v, inner) for v in value)
    if origin is dict:
        return isinstance(value, dict)
    if tp is bool:
        return isinstance(value, bool)
    if tp is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if tp is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if tp is str:
        return isinstance(value, str)
    return isinstance(value, tp)


def field_types(cls: type) -> dict[str, Any]:
    """Field name -> resolved type annotation of a config dataclass."""
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls)}


_MODEL_DEFAULTS: dict[str, Any] | None = None


def _liam_config_defaults() -> dict[str, Any]:
    """The keyword arguments LiamConfig takes, with their defaults (read once)."""
    global _MODEL_DEFAULTS
    if _MODEL_DEFAULTS is None:
        import inspect

        from liam_hf.modeling.configuration_liam import LiamConfig

        params = inspect.signature(LiamConfig.__init__).parameters.values()
        _MODEL_DEFAULTS = {
            p.name: p.default for p in params if p.name != "self" and p.kind is p.POSITIONAL_OR_KEYWORD
        }
    return _MODEL_DEFAULTS


#: LiamConfig keys that may be None or a dict by default; values of any type are checked by LiamConfig itself.
_FREE_MODEL_KEYS = {"clip_model_config", "clip_pretrained"}


def check_model_overrides(model: dict[str, Any], where: str = "config") -> None:
    """Unknown LiamConfig keys and values whose type differs from the default's are errors."""
    try:
        defaults = _liam_config_defaults()
    except ImportError:  # the model package is not importable: check later, when the model is built
        return
    for key, value in model.items():
        if key not in defaults:
            raise ConfigError(
                f"unknown model option {key!r} in {where}; LiamConfig has: "
                f"{sorted(k for k in defaults if not k.startswith('_'))}"
            )
        default = defaults[key]
        if key in _FREE_MODEL_KEYS or default is None or value is None:
            continue
        if isinstance(default, bool):
            ok = isinstance(value, bool)
        elif isinstance(default, int):
            ok = isinstance(value, int) and not isinstance(value, bool)
        elif isinstance(default, float):
            ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        else:
            ok = isinstance(value, type(default))
        if not ok:
            raise ConfigError(
                f"model option {key!r} in {where} must be {type(default).__name__} "
                f"(like its default {default!r}), got {value!r}"
            )


# --- loading -------------------------------------------------------------------------------------------


def read_config_file(path: str | Path, _seen: tuple[Path, ...] = ()) -> dict[str, Any]:
    """Read a YAML/JSON config, merging the file named by its `base:` key underneath (recursively)."""
    path = Path(path).resolve()
    if path in _seen:
        raise ConfigError(f"config {path} includes itself through 'base'")
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}")
    text = path.read_text(encoding="utf-8")
    try:
        data = json.loads(text) if path.suffix == ".json" else yaml.safe_load(text)
    except (json.JSONDecodeError, yaml.YAMLError) as exc:
        raise ConfigError(f"cannot parse config {path}: {exc}") from exc
    data = {} if data is None else data
    if not isinstance(data, dict):
        raise ConfigError(f"config {path} must be a mapping of fields, got {type(data).__name__}")
    base = data.pop("base", None)
    if base is None:
        return data
    if not isinstance(base, str):
        raise ConfigError(f"'base' in {path} must be a file name, got {base!r}")
    merged = read_config_file(path.parent / base, _seen + (path,))
    for key, value in data.items():
        if key == "model" and isinstance(value, dict) and isinstance(merged.get("model"), dict):
            merged["model"] = {**merged["model"], **value}
        else:
            merged[key] = value
    return merged


def build_config(cls: type, values: dict[str, Any], where: str = "config") -> Any:
    """Instantiate `cls` from a mapping, rejecting unknown keys and wrong types (naming key and source)."""
    types_ = field_types(cls)
    unknown = sorted(set(values) - set(types_))
    if unknown:
        raise ConfigError(f"unknown key(s) {unknown} in {where}; {cls.__name__} fields: {sorted(types_)}")
    for key, value in values.items():
        if not check_type(value, types_[key]):
            raise ConfigError(
                f"{key!r} in {where} must be {_type_name(types_[key])}, got {value!r} "
                f"({type(value).__name__})"
            )
        if isinstance(value, tuple):
            values[key] = list(value)
    if "model" in values:
        check_model_overrides(values["model"], where)
    return cls(**values)


def load_config(cls: type, path: str | Path | None = None, overrides: dict[str, Any] | None = None) -> Any:
    """Config of type `cls`: dataclass defaults < file at `path` < `overrides` (e.g. parsed CLI options)."""
    values: dict[str, Any] = {}
    if path is not None:
        values.update(read_config_file(path))
        build_config(cls, dict(values), where=str(path))  # name the file in errors about its own keys
    for key, value in (overrides or {}).items():
        if key == "model" and isinstance(value, dict):
            values["model"] = {**values.get("model", {}), **value}
        else:
            values[key] = value
    cfg = build_config(cls, values, where=str(path) if path else "options")
    if isinstance(cfg, TrainConfig):
        cfg = cfg.resolved()
        validate_train_config(cfg)
    return cfg


def validate_train_config(cfg: TrainConfig) -> None:
    """Value checks that types alone do not catch."""
    positive = ["batch_size", "gradient_accumulation_steps", "logging_steps"]
    for key in positive:
        if getattr(cfg, key) < 1:
            raise ConfigError(f"{key} must be >= 1, got {getattr(cfg, key)}")
    for key in ("max_steps", "num_epochs", "max_episodes", "max_frames", "stop_after_steps"):
        value = getattr(cfg, key)
        if value is not None and value < 1:
            raise ConfigError(f"{key} must be >= 1 or None, got {value}")
    if cfg.max_steps is None and cfg.num_epochs is None:
        raise ConfigError("set num_epochs or max_steps")
    if cfg.learning_rate <= 0:
        raise ConfigError(f"learning_rate must be > 0, got {cfg.learning_rate}")
    if cfg.save_steps < 0:
        raise ConfigError(f"save_steps must be >= 0, got {cfg.save_steps}")


def config_to_dict(cfg: Any) -> dict[str, Any]:
    """Plain dict of a config dataclass (for saving beside checkpoints and models)."""
    return dataclasses.asdict(cfg)


def save_config(cfg: Any, path: str | Path) -> None:
    """Write a config as JSON (the file it was loaded from plus overrides, fully resolved)."""
    Path(path).write_text(json.dumps(config_to_dict(cfg), indent=2, sort_keys=True) + "\n", encoding="utf-8")
