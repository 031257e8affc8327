"""The `liam` command: demo, pretrain, train, evaluate, predict, rollout, push, view.

Every option is a field of the command's config dataclass (liam_hf.commands.configs): `--config FILE`
loads a file under configs/, and each `--<field>` overrides that field. `--model KEY=VALUE` (repeatable)
sets a LiamConfig field. Lists take several values (`--splits valid_seen valid_unseen`); `none` clears an
optional value; booleans have `--x` / `--no-x`.
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import logging
import os
import sys
import types
from typing import Any, Literal, Union, get_args, get_origin

import yaml

from liam_hf.commands.configs import DemoConfig, PushConfig
from liam_hf.config_files import ConfigError, field_types, load_config
from liam_hf.evaluation.config import EvalConfig, PredictConfig, RolloutConfig
from liam_hf.training.config import TrainConfig
from liam_hf.viewer.config import ViewConfig

COMMANDS: dict[str, tuple[type, str]] = {
    "demo": (DemoConfig, "run the whole pipeline offline on synthetic data and print the results table"),
    "pretrain": (TrainConfig, "contrastive pre-training: --stage image-action (stage 1) or triple (stage 2)"),
    "train": (TrainConfig, "end-to-end action-prediction training with frozen CLIP"),
    "evaluate": (
        EvalConfig,
        "teacher-forced metrics + baselines (or Table 1 matching for pre-training models)",
    ),
    "predict": (PredictConfig, "roll the agent out on episodes without a plan, write actions per task id"),
    "rollout": (
        RolloutConfig,
        "closed loop in the synthetic environment: ALFRED's success rates of the model beside baseline "
        "policies",
    ),
    "push": (PushConfig, "upload model + processor + model card to the Hub (--dry-run writes the folder)"),
    "view": (ViewConfig, "self-contained HTML pages (and GIFs) of episodes, predictions or rollouts"),
}

#: the values of --log_level
LOG_LEVELS = ("debug", "info", "warning", "error")


def _none_or(conv: Any) -> Any:
    def parse(text: str) -> Any:
        return None if text.lower() in ("none", "null") else conv(text)

    parse.__name__ = getattr(conv, "__name__", "value")
    return parse


def _scalar(tp: Any) -> tuple[Any, list[Any] | None, bool]:
    """(converter, choices, optional) of a field type."""
    optional = False
    origin = get_origin(tp)
    if origin in (Union, types.UnionType):
        args = [a for a in get_args(tp) if a is not type(None)]
        optional = len(args) < len(get_args(tp))
        tp = args[0] if len(args) == 1 else tp
        origin = get_origin(tp)
    if origin is Literal:
        return str, list(get_args(tp)), optional
    if tp in (int, float, str):
        return tp, None, optional
    return str, None, optional


def _parse_model_item(text: str) -> tuple[str, Any]:
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"--model expects KEY=VALUE, got {text!r}")
    key, value = text.split("=", 1)
    return key.strip(), yaml.safe_load(value)


def add_config_options(parser: argparse.ArgumentParser, cls: type, skip: tuple[str, ...] = ()) -> None:
    """One `--<field>` option per dataclass field (defaults suppressed: only given options override)."""
    parser.add_argument("--config", default=None, help="config file (YAML or JSON) under configs/")
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        tp = field_types(cls)[f.name]
        flag = "--" + f.name
        alias = "--" + f.name.replace("_", "-")
        names = [flag] if alias == flag else [flag, alias]
        help_text = f.metadata.get("help", "")
        default = (
            f.default
            if f.default is not dataclasses.MISSING
            else (f.default_factory() if f.default_factory is not dataclasses.MISSING else None)
        )
        help_text += f" (default: {default!r})" if default not in (None, [], {}) else ""
        origin = get_origin(tp)
        inner_types = (
            [a for a in get_args(tp) if a is not type(None)] if origin in (Union, types.UnionType) else []
        )
        if f.name == "model":
            parser.add_argument(
                flag,
                dest="model",
                action="append",
                type=_parse_model_item,
                default=argparse.SUPPRESS,
                metavar="KEY=VALUE",
                help="LiamConfig field, repeatable (e.g. --model use_map=false)",
            )
        elif f.name == "resume":
            parser.add_argument(
                *names,
                dest=f.name,
                nargs="?",
                const="latest",
                default=argparse.SUPPRESS,
                help=help_text + "; bare --resume = latest",
            )
        elif tp is bool:
            parser.add_argument(
                *names,
                dest=f.name,
                action=argparse.BooleanOptionalAction,
                default=argparse.SUPPRESS,
                help=help_text,
            )
        elif origin is list or (inner_types and get_origin(inner_types[0]) is list):
            list_tp = tp if origin is list else inner_types[0]
            (inner,) = get_args(list_tp)
            parser.add_argument(
                *names, dest=f.name, nargs="*", type=inner, default=argparse.SUPPRESS, help=help_text
            )
        else:
            conv, choices, optional = _scalar(tp)
            parser.add_argument(
                *names,
                dest=f.name,
                type=_none_or(conv) if optional else conv,
                choices=choices,
                default=argparse.SUPPRESS,
                help=help_text,
                metavar=None if choices else f.name.upper(),
            )


def _description(name: str, help_text: str, cls: type) -> str:
    """A subcommand's --help description: its one-line help, then its config's docstring past the summary.

    The docstring's first paragraph restates the command (`liam X`: ...), so only its details follow.
    """
    details = inspect.cleandoc(cls.__doc__ or "").split("\n\n")[1:]
    return " ".join([f"liam {name}: {help_text}.", *(" ".join(d.split()) for d in details)])


def build_parser() -> argparse.ArgumentParser:
    """The `liam` parser with its subcommands."""
    parser = argparse.ArgumentParser(
        prog="liam",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument(
        "--log_level",
        default="warning",
        choices=LOG_LEVELS,
        help="messages shown on stderr (info: progress notes such as 'resumed from ...')",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (cls, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=_description(name, help_text, cls))
        if name == "pretrain":
            p.add_argument(
                "--stage",
                required=True,
                choices=["image-action", "triple"],
                help="pre-training stage (docs/design.md 1.6 / 1.7)",
            )
            add_config_options(p, cls, skip=("stage",))
        elif name == "train":
            add_config_options(p, cls, skip=("stage",))
        else:
            add_config_options(p, cls)
    return parser


def overrides_from_args(ns: argparse.Namespace) -> dict[str, Any]:
    """The options given on the command line, as config field overrides."""
    values = {k: v for k, v in vars(ns).items() if k not in ("command", "config", "log_level")}
    if "model" in values:
        values["model"] = dict(values["model"])
    return values


def config_from_args(ns: argparse.Namespace) -> Any:
    """Config of the subcommand: its file plus the command-line overrides."""
    cls = COMMANDS[ns.command][0]
    overrides = overrides_from_args(ns)
    if ns.command == "train":
        overrides["stage"] = "train"
    cfg = load_config(cls, ns.config, overrides)
    if ns.command == "pretrain" and cfg.stage not in ("image-action", "triple"):
        raise ConfigError(f"pretrain needs stage image-action or triple, got {cfg.stage!r}")
    return cfg


def validator_for(cfg: Any) -> Any:
    """The validation callback of a training run with `eval_steps` set (None otherwise)."""
    if not cfg.eval_steps:
        return None
    from liam_hf.evaluation.validation import Validator

    return Validator(
        cfg.data_source,
        cfg.eval_split,
        max_episodes=cfg.eval_max_episodes,
        map_object_classes=tuple(cfg.map_object_classes),
        max_frames=cfg.max_frames,
        mixed_precision=cfg.mixed_precision,
    )


def run_command(command: str, cfg: Any) -> Any:
    """Run one subcommand with a loaded config."""
    if command in ("train", "pretrain"):
        from liam_hf.training.trainer import run_from_env, train

        run_from_env()
        out = train(cfg, validator=validator_for(cfg))
        print(f"saved to {out}")
        return out
    if command == "evaluate":
        from liam_hf.evaluation.evaluate import evaluate
        from liam_hf.evaluation.report import results_table

        results = evaluate(cfg)
        print(results_table(results))
        return results
    if command == "predict":
        from liam_hf.evaluation.evaluate import predict

        out = predict(cfg)
        print(f"wrote actions for {len(out)} episodes to {cfg.output}")
        return out
    if command == "rollout":
        from liam_hf.evaluation.rollout import rollout, rollout_table

        results = rollout(cfg)
        print(rollout_table(results))
        print(f"wrote {cfg.output_dir}/rollouts.json and rollouts.md")
        return results
    if command == "push":
        from liam_hf.commands.push import push

        return push(cfg)
    if command == "view":
        from liam_hf.viewer.view import view

        index = view(cfg)
        print(f"wrote {index}")
        return index
    if command == "demo":
        from liam_hf.commands.demo import run_demo

        return run_demo(cfg)
    raise ValueError(f"unknown command {command!r}")


def configure_logging(level: str) -> None:
    """Show this package's log records at `level` and above on stderr (other libraries stay at warning)."""
    handler = logging.StreamHandler()
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s", "%H:%M:%S"))
    package = logging.getLogger("liam_hf")
    package.handlers[:] = [handler]
    package.setLevel(level.upper())
    package.propagate = False


def user_errors() -> tuple[type[BaseException], ...]:
    """The exception types that mean bad input: reported as one line and exit status 2, no traceback."""
    from liam_hf.data.errors import DataError
    from liam_hf.evaluation.predictions import PredictionsFormatError
    from liam_hf.loading import CheckpointError

    return (ConfigError, CheckpointError, DataError, PredictionsFormatError, FileNotFoundError)


#: The switches datasets and huggingface_hub (whose switch transformers' bars follow) read at import.
LIBRARY_BAR_VARIABLES = ("HF_DATASETS_DISABLE_PROGRESS_BARS", "HF_HUB_DISABLE_PROGRESS_BARS")


def quiet_library_bars(progress_bar: bool, stream: Any = None) -> bool:
    """Hide datasets' and transformers' own bars ("Generating train split", "Loading weights") as liam's.

    liam's bars draw only with `progress_bar` on a terminal; the libraries' drew everywhere, so logs of
    `--no-progress_bar` runs filled with their frames. Set through the environment for libraries not imported
    yet (and worker processes), and through their switches for those already imported. Returns whether they
    were hidden.
    """
    stream = sys.stderr if stream is None else stream
    if progress_bar and stream.isatty():
        return False
    os.environ.update(dict.fromkeys(LIBRARY_BAR_VARIABLES, "1"))
    if "huggingface_hub" in sys.modules:
        sys.modules["huggingface_hub"].utils.disable_progress_bars()
    if "datasets" in sys.modules:
        sys.modules["datasets"].disable_progress_bars()
    if "transformers" in sys.modules:
        from transformers.utils import logging as transformers_logging

        transformers_logging.disable_progress_bar()
    return True


def main(argv: list[str] | None = None) -> int:
    """Entry point of the `liam` console script."""
    parser = build_parser()
    ns = parser.parse_args(argv)
    configure_logging(ns.log_level)
    try:
        cfg = config_from_args(ns)
    except ConfigError as exc:
        parser.exit(2, f"liam {ns.command}: error: {exc}\n")
    quiet_library_bars(getattr(cfg, "progress_bar", True))
    try:
        run_command(ns.command, cfg)
    except Exception as exc:
        if not isinstance(exc, user_errors()):
            raise
        # bad input found by the checks that run before any work: one clear line
        parser.exit(2, f"liam {ns.command}: error: {exc}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
