"""Configs of the commands above training and evaluation (`liam demo`, `liam push`).

Also the config class of every `liam` subcommand.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from liam_hf.config_files import check_ranges
from liam_hf.config_files import config_field as _help
from liam_hf.evaluation.config import EvalConfig, PredictConfig, RolloutConfig
from liam_hf.training.config import TrainConfig
from liam_hf.viewer.config import ViewConfig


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
    gifs: list[str] = _help(  # noqa: RUF009 (a dataclasses.field with a help text)
        "a few episode animations (.gif / .mp4 of `liam view --gif`) to show in the model card",
        default_factory=list,
    )

    def validate(self) -> None:
        """Non-empty names (an empty repo id or folder is an error naming the field)."""
        check_ranges(
            self,
            dict.fromkeys(("model_path", "repo_id", "results", "dry_run_dir", "commit_message"), "nonempty"),
        )


@dataclass
class DemoConfig:
    """`liam demo`: the whole pipeline offline on synthetic data with a small CLIP (docs/design.md 5.2)."""

    out: str = _help("demo folder (data, runs, results)", default="demo_out")
    num_train: int = _help("synthetic training trajectories", default=640)
    num_valid: int = _help("synthetic trajectories per validation split", default=40)
    seed: int = _help("seed for data and training", default=0)
    num_floor_plans: int = _help("synthetic floor plans of train / valid_seen", default=48)
    image_action_steps: int = _help("image-action pre-training steps (64 pairs each)", default=200)
    triple_steps: int = _help("triple pre-training steps (3 episodes each)", default=200)
    train_steps: int = _help("end-to-end optimisation steps", default=2000)
    train_batch_size: int = _help("end-to-end episodes per batch", default=8)
    train_learning_rate: float = _help("end-to-end peak learning rate (cosine to a tenth)", default=1e-3)
    use_map: bool = _help(
        "give the end-to-end model the semantic maps (slower: a conv over 60x60 per step)", default=False
    )
    mixed_precision: Literal["auto", "no", "bf16", "fp16"] = _help(
        "auto: bf16 where the hardware runs it natively (CUDA with bf16, AMX / AVX512_BF16 CPUs), else fp32 "
        "(no)",
        default="auto",
    )
    rollout: bool = _help(
        "end with a closed-loop rollout of the model and the baseline policies on valid_unseen", default=True
    )
    progress_bar: bool = _help("show progress bars", default=True)

    def validate(self) -> None:
        """Ranges of every field (0 trajectories or steps, a negative seed, ... are errors naming it)."""
        check_ranges(self, DEMO_RANGES)


#: DemoConfig field -> its range (liam_hf.config_files.check_ranges)
DEMO_RANGES = {
    "out": "nonempty",
    **dict.fromkeys(
        (
            "num_train",
            "num_valid",
            "num_floor_plans",
            "image_action_steps",
            "triple_steps",
            "train_steps",
            "train_batch_size",
        ),
        ">= 1",
    ),
    "train_learning_rate": "> 0",
    "seed": "in [0, 9223372036854775807]",
}


CONFIG_CLASSES: dict[str, type] = {
    "train": TrainConfig,
    "pretrain": TrainConfig,
    "evaluate": EvalConfig,
    "predict": PredictConfig,
    "rollout": RolloutConfig,
    "push": PushConfig,
    "demo": DemoConfig,
    "view": ViewConfig,
}
