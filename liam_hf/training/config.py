"""`TrainConfig`: the settings of `liam pretrain` and `liam train` (the authors' defaults per stage).

Loaded from files under `configs/` plus overrides by `liam_hf.config_files.load_config`.
"""

# ruff: noqa: RUF009  (`config_field` is dataclasses.field with a help text; ruff cannot see that)
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Literal

from liam_hf.config_files import ConfigError, check_ranges
from liam_hf.config_files import config_field as _help

#: The authors' settings per stage (docs/design.md 5.1); a config file or an option overrides them.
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


@dataclass
class TrainConfig:
    """`liam pretrain --stage image-action|triple` and `liam train` (docs/design.md 5.1)."""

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
    group_by_length: bool = _help(
        "batch episodes of similar length together, as transformers' group_by_length: less padding, faster "
        "steps (train and triple stages, not streaming)",
        default=False,
    )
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
    mixed_precision: Literal["auto", "no", "bf16", "fp16"] = _help(
        "auto: bf16 where the hardware runs it natively (CUDA with bf16, AMX / AVX512_BF16 CPUs), else fp32 "
        "(no)",
        default="auto",
    )
    seed: int = _help("random seed (data order, dropout, init)", default=0)
    save_steps: int = _help("write a checkpoint every N optimisation steps (0: only at the end)", default=500)
    save_total_limit: int | None = _help("keep at most this many checkpoints", default=2)
    logging_steps: int = _help("log loss / learning rate every N optimisation steps", default=10)
    log_with: Literal["tensorboard", "none"] = _help("experiment tracker", default="tensorboard")
    progress_bar: bool = _help("show a tqdm bar with loss and throughput (on a terminal)", default=True)
    resume: str | None = _help("resume from a checkpoint folder, or 'latest' in output_dir", default=None)
    overwrite: bool = _help(
        "replace an earlier run in output_dir (its checkpoints, log and model; feature_cache/ stays)",
        default=False,
    )
    eval_steps: int = _help(
        "validate every N optimisation steps on eval_split, log eval/accuracy and eval/macro_f1 and keep the "
        "best model in <output_dir>/best (0: never; train stage only)",
        default=0,
    )
    eval_split: str = _help(
        "split validated on every eval_steps (one annotation per trial)", default="valid_seen"
    )
    eval_max_episodes: int | None = _help("validate on at most this many episodes (None: all)", default=None)
    metric_for_best_model: Literal["accuracy", "macro_f1"] = _help(
        "validation metric that decides the best model", default="macro_f1"
    )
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

    def validate(self) -> None:
        """Value checks that types alone do not catch (each error names the field and its range)."""
        check_ranges(self, TRAIN_RANGES)
        if self.max_steps is None and self.num_epochs is None:
            raise ConfigError("set num_epochs or max_steps")
        if self.min_learning_rate > self.learning_rate:
            raise ConfigError(
                f"min_learning_rate ({self.min_learning_rate}) must be <= learning_rate "
                f"({self.learning_rate})"
            )
        if self.resume and self.overwrite:
            raise ConfigError("resume and overwrite exclude each other: continue the run or replace it")
        if self.eval_steps and self.stage != "train":
            raise ConfigError(
                f"eval_steps validates action prediction (stage train); stage is {self.stage!r}"
            )
        if self.group_by_length and (self.stage == "image-action" or self.streaming):
            raise ConfigError(
                "group_by_length groups whole episodes of a loaded dataset: not for stage image-action "
                "(single frames) or streaming"
            )
        if len(set(self.map_object_classes)) != len(self.map_object_classes):
            raise ConfigError(f"map_object_classes has duplicates: {self.map_object_classes}")


#: TrainConfig field -> its range (liam_hf.config_files.check_ranges); None always passes where allowed
TRAIN_RANGES = {
    **dict.fromkeys(
        ("data_source", "output_dir", "train_split", "init_from", "feature_cache", "resume", "eval_split"),
        "nonempty",
    ),
    **dict.fromkeys(
        (
            "batch_size",
            "gradient_accumulation_steps",
            "logging_steps",
            "max_steps",
            "num_epochs",
            "max_episodes",
            "max_frames",
            "stop_after_steps",
            "save_total_limit",
            "eval_max_episodes",
        ),
        ">= 1",
    ),
    **dict.fromkeys(
        ("num_workers", "warmup_steps", "save_steps", "min_learning_rate", "weight_decay", "eval_steps"),
        ">= 0",
    ),
    **dict.fromkeys(("learning_rate", "adam_epsilon", "max_grad_norm"), "> 0"),
    **dict.fromkeys(("adam_beta1", "adam_beta2"), "in [0, 1)"),
    "seed": "in [0, 9223372036854775807]",
}
