"""Config files and config dataclasses: the one mechanism every `liam` command's settings go through.

A config file (YAML or JSON) sets fields of a config dataclass; `base:` names another file (relative to
this one) whose fields are read first. Command-line options override the file. Unknown keys and values of
the wrong type are errors raised before anything runs; a dataclass's own `validate()` checks ranges. The
`model` field is a dict of `LiamConfig` overrides; its keys are checked against `LiamConfig` too.
Each layer defines its own config dataclasses with `config_field` (training: `TrainConfig`, evaluation:
`EvalConfig` / `PredictConfig`, commands: `DemoConfig` / `PushConfig`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import types
import typing
from dataclasses import field
from pathlib import Path
from typing import Any, Literal, Union, get_args, get_origin

import yaml


class ConfigError(ValueError):
    """A config file or option that cannot be used (unknown key, wrong type, bad value)."""


def config_field(text: str, **kw: Any) -> Any:
    """A dataclass field carrying its help text (shown by `liam <command> --help`)."""
    return field(metadata={"help": text}, **kw)


def tqdm_disable(progress_bar: bool) -> bool | None:
    """Tqdm's ``disable`` for a ``progress_bar`` option.

    False hides the bar; True draws it only on a terminal (tqdm's None), so logs, pipes and CI output hold
    no bar frames.
    """
    return None if progress_bar else True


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


def check_model_values(model: dict[str, Any], where: str = "config") -> None:
    """Range checks of `model` overrides, by LiamConfig itself (num_hidden_layers -1 is an error here)."""
    try:
        from liam_hf.modeling.configuration_liam import LiamConfig
    except ImportError:  # the model package is not importable: checked when the model is built
        return
    # a placeholder CLIP config stands in for one looked up by name: only the LIAM fields are checked here
    clip = model.get("clip_model_config") or {"embed_dim": 1, "vision_cfg": {}, "text_cfg": {}}
    try:
        LiamConfig(**{**model, "clip_model_config": clip})
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"model options in {where}: {exc}") from exc


# --- value ranges ---------------------------------------------------------------------------------------

_BOUND = re.compile(r"^(>=|>|<=|<) (-?[\d.e+-]+)$")
_INTERVAL = re.compile(r"^in ([\[(])(-?[\d.e+-]+), (-?[\d.e+-]+)([\])])$")


def _fits(value: Any, rule: str) -> bool:
    if rule == "nonempty":
        return (
            len(value) > 0 and all(not isinstance(v, str) or v.strip() for v in value)
            if isinstance(value, list)
            else bool(str(value).strip())
        )
    if isinstance(value, float) and not math.isfinite(value):
        return False
    if m := _BOUND.match(rule):
        op, bound = m.group(1), float(m.group(2))
        return {">=": value >= bound, ">": value > bound, "<=": value <= bound, "<": value < bound}[op]
    if m := _INTERVAL.match(rule):
        lo, hi = float(m.group(2)), float(m.group(3))
        above = value >= lo if m.group(1) == "[" else value > lo
        below = value <= hi if m.group(4) == "]" else value < hi
        return above and below
    raise ValueError(f"unknown range rule {rule!r}")


def check_ranges(cfg: Any, rules: dict[str, str]) -> None:
    """Check fields against rules ('>= 1', '> 0', 'in [0, 1)', 'nonempty'); None passes (the type allows it).

    A list field's numeric rule applies to each element. The error names the field and the expected range.
    """
    for name, rule in rules.items():
        value = getattr(cfg, name)
        if value is None:
            continue
        items = value if isinstance(value, list) and rule != "nonempty" else [value]
        for item in items:
            if not _fits(item, rule):
                what = rule if isinstance(item, int) else f"a finite number {rule}"
                what = "non-empty" if rule == "nonempty" else what
                each = " (each element)" if items is value else ""
                raise ConfigError(f"{name} must be {what}{each}, got {value!r}")


def check_writable_folder(path: str | Path, name: str) -> None:
    """Refuse an output folder that is a file, lies under a file, or cannot be written (before any work)."""
    path = Path(path)
    probe = path
    while not probe.exists() and probe.parent != probe:
        probe = probe.parent
    if not probe.is_dir():
        where = "is a file" if probe == path else f"lies under the file {probe}"
        raise ConfigError(f"{name} {path} {where}, not a folder")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise ConfigError(f"{name} {path}: {probe} is not writable")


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
        check_model_values(values["model"], where)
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
    resolved = getattr(cfg, "resolved", None)
    if resolved is not None:
        cfg = resolved()
    validate = getattr(cfg, "validate", None)
    if validate is not None:
        validate()
    return cfg


def config_to_dict(cfg: Any) -> dict[str, Any]:
    """Plain dict of a config dataclass (for saving beside checkpoints and models)."""
    return dataclasses.asdict(cfg)


def save_config(cfg: Any, path: str | Path) -> None:
    """Write a config as JSON (the file it was loaded from plus overrides, fully resolved)."""
    Path(path).write_text(json.dumps(config_to_dict(cfg), indent=2, sort_keys=True) + "\n", encoding="utf-8")
