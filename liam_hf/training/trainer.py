"""The accelerate training loop shared by the three stages (docs/design.md 5.1).

One optimisation step consumes a *global batch* of `batch_size * gradient_accumulation_steps * world_size`
samples (pairs for image-action, episodes otherwise). The data order is a pure function of (seed, epoch): a
seeded permutation per epoch, cut into global batches, each cut into micro-batches of `batch_size`, rank r
taking micro-batches r*A .. r*A+A-1. Because the order never depends on the number of processes or on
where a run started, `--resume` jumps straight to step k (no replay of consumed batches) and a 2-process run
sees the same global batches as a 1-process run.

Losses are normalised over the global batch: for `train` the action / object / progress sums are divided by
the step counts of the whole global batch (all-reduced), so 2 x 8 episodes, 1 x 16 and 1 x 8 with two
accumulation steps give the same gradient. A contrastive loss is not a sum over samples (its matrix spans
the batch), so in pre-training the unit is one contrastive batch of `batch_size`, and a global step averages
the `world_size * A` batch losses: 2 processes equal 1 process with twice the accumulation steps.

Dropout is reseeded before every micro-batch from (seed, step, global micro-batch index), so a micro-batch
gets the same randomness whatever the process layout and a resumed run replays exactly; the RNG states are
saved in each checkpoint too (as JSON, liam_hf.training.checkpoint).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import math
import os
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from liam_hf.config_files import ConfigError, config_to_dict, save_config, tqdm_disable
from liam_hf.data.alfred import hub_dataset_id
from liam_hf.data.collators import EpisodeCollator, PairCollator, episode_length
from liam_hf.data.errors import DataError
from liam_hf.data.parquet import split_by_node
from liam_hf.data.rows import frame_counts, load_rows
from liam_hf.hub import make_model_card
from liam_hf.loading import TRAINING_CONFIG_FILE, CheckpointError, model_kind, read_model_folder
from liam_hf.modeling.modeling_liam import weighted_loss
from liam_hf.precision import model_width, resolve_precision
from liam_hf.processing.processing_liam import STOP_ACTION
from liam_hf.training.checkpoint import (
    TrainingState,
    check_resumable,
    latest_checkpoint,
    load_training_state,
    read_checkpoint,
    save_training_state,
    write_checkpoint,
)
from liam_hf.training.config import TrainConfig
from liam_hf.training.run_folder import (
    BEST_DIR,
    BEST_FILE,
    LOG_FILE,
    check_run_folder,
    clear_run,
    run_lock,
    save_model_atomically,
)

logger = logging.getLogger(__name__)


# --- model --------------------------------------------------------------------------------------------


def build_model(cfg: TrainConfig) -> tuple[torch.nn.Module, Any]:
    """The model of the stage (fresh from open_clip, or initialised from `init_from`) and its processor."""
    from liam_hf.modeling.modeling_liam import LiamForActionPrediction, LiamForContrastivePretraining
    from liam_hf.processing.processing_liam import LiamProcessor

    kwargs = dict(cfg.model)
    name = kwargs.pop("clip_model_name", "ViT-B-32")
    pretrained = kwargs.pop("clip_pretrained", None)
    if cfg.init_from:
        # the backbone comes from the model we start from; a different one asked for here is an error
        saved = read_model_folder(cfg.init_from)
        clip_cfg = kwargs.pop("clip_model_config", None)
        if clip_cfg is not None and clip_cfg != saved.get("clip_model_config"):
            raise CheckpointError(
                f"init_from={cfg.init_from} has another CLIP architecture than "
                "model.clip_model_config; drop clip_model_config or start from scratch"
            )
    if cfg.stage in ("image-action", "triple"):
        kwargs["pretraining_stage"] = cfg.stage
        if cfg.init_from:
            if model_kind(cfg.init_from) != "pretraining":
                raise CheckpointError(
                    f"init_from={cfg.init_from} is an action-prediction model; pre-training "
                    "continues from a LiamForContrastivePretraining folder"
                )
            model = LiamForContrastivePretraining.from_pretrained(cfg.init_from, **kwargs)
        else:
            model = LiamForContrastivePretraining.from_open_clip(name, pretrained=pretrained, **kwargs)
    else:
        if cfg.init_from:
            kind = model_kind(cfg.init_from)
            if kind == "pretraining":
                model = LiamForActionPrediction.from_pretraining(cfg.init_from, **kwargs)
            else:
                model = LiamForActionPrediction.from_pretrained(cfg.init_from, **kwargs)
        else:
            model = LiamForActionPrediction.from_open_clip(name, pretrained=pretrained, **kwargs)
    processor = LiamProcessor.from_config(model.config)
    return model, processor


# --- data --------------------------------------------------------------------------------------------------


def check_rows(rows: Any, cfg: TrainConfig, where: str) -> list[list[str]] | None:
    """Refuse data that cannot train this stage, before any step runs (map-style: all rows; stream: first).

    Returns the actions column of map-style rows, which the batch plan reads too (None for a stream).
    """
    map_style = hasattr(rows, "__len__")
    if map_style:
        if len(rows) == 0:
            raise DataError(f"{where} is empty: no episodes to train on")
        actions = rows["actions"]
        num_frames = None
    else:
        first = next(iter(rows.take(1)), None)
        if first is None:
            raise DataError(f"{where} is empty: no episodes to train on")
        actions = [first["actions"]]
        num_frames = [len(first["frames"])]
    missing = sum(1 for a in actions if len(a) == 0)
    if missing:
        raise DataError(
            f"{where}: {missing} of {len(actions)} episodes have no actions (a split without a plan, "
            "e.g. tests_seen?); training needs expert actions"
        )
    needs_frames = cfg.stage != "train" or cfg.model.get("use_images", True)
    if needs_frames:
        if num_frames is None:
            num_frames = frame_counts(rows)
        short = sum(1 for n, a in zip(num_frames, actions, strict=True) if n < len(a))
        if short:
            hint = (
                " set model.use_images=false to train without pixels"
                if cfg.stage == "train"
                else " pre-training needs frames"
            )
            raise DataError(
                f"{where}: {short} of {len(actions)} episodes have fewer frames than actions;{hint}"
            )
    return actions if map_style else None


# --- the batch plan -----------------------------------------------------------------------------------------

#: group_by_length sorts by length within mega-batches of this many global batches (transformers' 50).
GROUP_MEGA_BATCHES = 50


class BatchPlan:
    """Global data order: which units (row indices or (row, t) pairs) each micro-batch of each step holds.

    Each epoch is a seeded permutation of the units. With `lengths` (one per unit: group_by_length), the
    permutation is cut into mega-batches of `GROUP_MEGA_BATCHES` global batches, each sorted by length, and
    the global batches of the epoch are then shuffled: every micro-batch holds episodes of similar length, as
    in transformers' LengthGroupedSampler.
    """

    def __init__(
        self,
        units: Sequence[Any],
        batch_size: int,
        accumulation: int,
        world_size: int,
        seed: int,
        lengths: Sequence[int] | None = None,
    ) -> None:
        if not units:
            raise DataError("no training samples")
        if lengths is not None and len(lengths) != len(units):
            raise ValueError(f"lengths: {len(lengths)} for {len(units)} units")
        self.units = list(units)
        self.lengths = None if lengths is None else np.asarray(lengths)
        self.batch_size, self.accumulation, self.world_size, self.seed = (
            batch_size,
            accumulation,
            world_size,
            seed,
        )
        self.global_batch = batch_size * accumulation * world_size
        self.steps_per_epoch = max(1, math.ceil(len(self.units) / self.global_batch))
        self._perm: tuple[int, np.ndarray] | None = None

    def _permutation(self, epoch: int) -> np.ndarray:
        if self._perm is None or self._perm[0] != epoch:
            rng = np.random.default_rng([self.seed, epoch])
            perm = rng.permutation(len(self.units))
            if self.lengths is not None:
                perm = self._grouped(perm, rng)
            self._perm = (epoch, perm)
        return self._perm[1]

    def _grouped(self, perm: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """`perm` sorted by length (longest first) in each mega-batch, then its global batches shuffled."""
        mega = self.global_batch * GROUP_MEGA_BATCHES
        chunks = [perm[s : s + mega] for s in range(0, len(perm), mega)]
        ordered = np.concatenate([c[np.argsort(-self.lengths[c], kind="stable")] for c in chunks])
        batches = [ordered[s : s + self.global_batch] for s in range(0, len(ordered), self.global_batch)]
        full = [b for b in batches if len(b) == self.global_batch]
        order = rng.permutation(len(full))
        return np.concatenate([full[i] for i in order] + batches[len(full) :])

    def micro_batch(self, step: int, rank: int, micro: int) -> list[Any]:
        """Units of micro-batch `micro` (0..A-1) of process `rank` at optimisation step `step`."""
        epoch, within = divmod(step, self.steps_per_epoch)
        perm = self._permutation(epoch)
        start = within * self.global_batch + (rank * self.accumulation + micro) * self.batch_size
        return [self.units[perm[(start + j) % len(perm)]] for j in range(self.batch_size)]


class _PlanDataset(torch.utils.data.Dataset):
    """Item k = the collated micro-batch k of this rank, counting from `start_step`.

    A map-style dataset, so that DataLoader workers collate the micro-batches.
    """

    def __init__(
        self, plan: BatchPlan, rows: Any, collate: Any, rank: int, start_step: int, end_step: int, pairs: bool
    ) -> None:
        self.plan, self.rows, self.collate, self.rank = plan, rows, collate, rank
        self.start, self.end, self.pairs = start_step, end_step, pairs

    def __len__(self) -> int:
        return (self.end - self.start) * self.plan.accumulation

    def __getitem__(self, k: int) -> dict[str, torch.Tensor]:
        step, micro = divmod(k, self.plan.accumulation)
        units = self.plan.micro_batch(self.start + step, self.rank, micro)
        fetched = rows_by_index(self.rows, [int(u[0]) if self.pairs else int(u) for u in units])
        if self.pairs:
            return self.collate([(fetched[int(i)], int(t)) for i, t in units])
        return self.collate([fetched[int(i)] for i in units])


def rows_by_index(rows: Any, indices: Sequence[int]) -> dict[int, dict[str, Any]]:
    """{index: row} of the distinct indices, read in one batch where the rows are a ``datasets.Dataset``.

    One read of 64 rows costs about what two single-row reads cost.
    """
    ids = sorted(set(indices))
    if not hasattr(rows, "column_names") or not ids:
        return {i: rows[i] for i in ids}
    columns = rows[ids]
    return {i: {name: columns[name][j] for name in columns} for j, i in enumerate(ids)}


def _stream_micro_batches(
    rows: Any, collate: Any, batch_size: int, pairs: bool, max_frames: int | None, skip: int
) -> Iterator[dict[str, torch.Tensor]]:
    """Micro-batches from this node's share of a stream, epoch after epoch, skipping the first `skip`."""
    epoch, produced = 0, 0
    while True:
        if hasattr(rows, "set_epoch"):
            rows.set_epoch(epoch)
        buf: list[Any] = []
        empty = True
        for row in rows:
            empty = False
            units = (
                [
                    (row, t)
                    for t in range(episode_length(row, max_frames) - 1)
                    if row["actions"][t] != STOP_ACTION
                ]
                if pairs
                else [row]
            )
            for u in units:
                buf.append(u)
                if len(buf) == batch_size:
                    if produced >= skip:
                        yield collate(buf)
                    produced += 1
                    buf = []
        if empty:
            raise DataError("this process's share of the stream is empty (fewer shards than processes?)")
        epoch += 1


# --- schedule and losses ------------------------------------------------------------------------------------


def cosine_lambda(total_steps: int, warmup_steps: int, min_ratio: float):
    """LR multiplier: linear warm-up, then cosine from 1 to `min_ratio` at `total_steps`."""

    def fn(step: int) -> float:
        if warmup_steps and step < warmup_steps:
            return (step + 1) / warmup_steps
        progress = min(1.0, (step - warmup_steps) / max(1, total_steps - warmup_steps))
        return min_ratio + (1.0 - min_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))

    return fn


def combine_losses(
    sums: dict[str, torch.Tensor], counts: dict[str, torch.Tensor], config: Any
) -> torch.Tensor:
    """The model's weighted loss with each term's sum (this micro-batch) divided by its global count."""
    return weighted_loss(sums, counts, config)


# --- the loop -----------------------------------------------------------------------------------------------


def planned_model_width(cfg: TrainConfig) -> int:
    """`model_width` of the model the stage builds, read before it exists (the accelerator comes first)."""
    from liam_hf.modeling.configuration_liam import LiamConfig

    if cfg.init_from:
        return model_width(read_model_folder(cfg.init_from))
    return model_width(LiamConfig(**{k: v for k, v in cfg.model.items() if k != "clip_pretrained"}))


def make_accelerator(cfg: TrainConfig) -> Any:
    """Accelerator for this machine.

    CPU ranks under torchrun use gloo (accelerate needs cpu=True for that).
    """
    from accelerate import Accelerator
    from accelerate.state import AcceleratorState, GradientState
    from accelerate.utils import DistributedDataParallelKwargs, ProjectConfiguration

    # several runs in one process (the demo, tests) may differ in mixed precision: start from a fresh
    # accelerator state (the process group, in PartialState, is kept)
    AcceleratorState._reset_state(reset_partial_state=False)
    GradientState._reset_state()
    on_cpu = not torch.cuda.is_available()
    project = ProjectConfiguration(project_dir=cfg.output_dir, logging_dir=str(Path(cfg.output_dir) / "logs"))
    # some parameters take no part in a given configuration (the no-pixels placeholder when frames are
    # given, ...): DDP must not wait for their gradients
    ddp = DistributedDataParallelKwargs(find_unused_parameters=True)
    return Accelerator(
        mixed_precision=resolve_precision(
            cfg.mixed_precision, "cpu" if on_cpu else "cuda", width=planned_model_width(cfg)
        ),
        cpu=on_cpu,
        project_config=project,
        log_with=None if cfg.log_with == "none" else cfg.log_with,
        kwargs_handlers=[ddp],
    )


def _to_device(batch: dict[str, Any], device: torch.device) -> dict[str, Any]:
    return {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}


def _resolve_resume(cfg: TrainConfig) -> Path | None:
    if not cfg.resume:
        return None
    if cfg.resume == "latest":
        path = latest_checkpoint(cfg.output_dir)
        if path is None:
            raise CheckpointError(f"--resume latest: no complete checkpoint in {cfg.output_dir}")
    else:
        path = Path(cfg.resume)
    _, saved = read_checkpoint(path)
    check_resumable(saved, config_to_dict(cfg), str(path))
    return path


def _hparams(cfg: TrainConfig) -> dict[str, Any]:
    out = {}
    for k, v in config_to_dict(cfg).items():
        out[k] = v if isinstance(v, (int, float, str, bool)) else json.dumps(v)
    return out


def _plan_info(plan: BatchPlan | None) -> dict[str, Any] | None:
    """What a checkpoint records of the data order, to refuse resuming on other data (None: a stream)."""
    if plan is None:
        return None
    digest = hashlib.sha256(json.dumps(plan.units).encode()).hexdigest()
    return {
        "num_units": len(plan.units),
        "units_sha256": digest,
        "global_batch": plan.global_batch,
        "steps_per_epoch": plan.steps_per_epoch,
        "seed": plan.seed,
        # only when set, so checkpoints written before the option existed still resume
        **({"group_by_length": True} if plan.lengths is not None else {}),
    }


@dataclass
class _Run:
    """What the steps of one training run share.

    The model and optimizer are those `accelerator.prepare` made.
    """

    cfg: TrainConfig
    accelerator: Any
    out: Path
    model: Any
    optimizer: Any
    scheduler: Any
    total_steps: int
    plan: BatchPlan | None
    start_step: int = 0
    saved: TrainingState = field(init=False)
    t_last: float = field(default_factory=time.perf_counter)
    samples_since: int = 0
    processor: Any = None
    validator: Callable[[Any, Any], dict[str, float]] | None = None
    best_metric: float = -math.inf

    def __post_init__(self) -> None:
        unwrapped = self.accelerator.unwrap_model(self.model)
        self.saved = TrainingState(unwrapped, self.optimizer, self.scheduler, self.accelerator.scaler)

    @property
    def end_step(self) -> int:
        stop = self.cfg.stop_after_steps
        return self.total_steps if stop is None else min(self.total_steps, stop)


def train(cfg: TrainConfig, validator: Callable[[Any, Any], dict[str, float]] | None = None) -> Path:
    """Run one stage; returns the output folder (a `save_pretrained` model + processor).

    `validator(model, processor) -> {"accuracy", "macro_f1", ...}` (e.g. `liam_hf.evaluation.validation.
    Validator`, which the `liam train` command builds when `eval_steps` is set) runs every `eval_steps`
    steps on the main process; the best model by `metric_for_best_model` is kept in `<output_dir>/best`.

    Every check (config values, output folder, resume checkpoint, init model, dataset) runs before the first
    step; the folder is locked for the run's lifetime (liam_hf.training.run_folder).
    """
    if cfg.batch_size is None:
        cfg = cfg.resolved()
    out = Path(cfg.output_dir)
    check_run_folder(out, resume=bool(cfg.resume), overwrite=cfg.overwrite)
    resume_dir = _resolve_resume(cfg)
    accelerator = make_accelerator(cfg)
    with run_lock(out, hold=accelerator.is_main_process):
        if cfg.overwrite and accelerator.is_main_process:
            clear_run(out)
        accelerator.wait_for_everyone()
        run, processor, batches = _prepare(cfg, accelerator, resume_dir)
        run.processor, run.validator = processor, validator if cfg.eval_steps else None
        run.best_metric = _best_so_far(out, cfg) if resume_dir else -math.inf
        step = _loop(run, batches)
        if step < run.total_steps:  # stopped early on purpose (stop_after_steps): checkpointed to resume
            accelerator.end_training()
            return out
        if accelerator.is_main_process:
            save_model_atomically(out, lambda d: _save_model(d, run.saved.model, processor, cfg))
        accelerator.wait_for_everyone()
        accelerator.end_training()
    return out


def _prepare(
    cfg: TrainConfig, accelerator: Any, resume_dir: Path | None
) -> tuple[_Run, Any, Iterator[dict[str, torch.Tensor]]]:
    """Data, model, plan, optimizer and the restored state: everything the loop needs, checked."""
    with accelerator.main_process_first():  # the first process fills the datasets cache, the others read it
        rows = load_rows(
            cfg.data_source,
            cfg.train_split,
            annotations=cfg.annotations,
            streaming=cfg.streaming,
            max_episodes=cfg.max_episodes,
        )
    actions = check_rows(rows, cfg, f"{cfg.data_source} split {cfg.train_split!r}")
    torch.manual_seed(cfg.seed)
    model, processor = build_model(cfg)
    plan, total_steps = _batch_plan(cfg, rows, actions, accelerator.num_processes)
    collate = _collator(cfg, model, processor, rows, accelerator, plan, total_steps)
    optimizer, scheduler = _optimizer(cfg, model, total_steps)
    model, optimizer = accelerator.prepare(model, optimizer)
    run = _Run(cfg, accelerator, Path(cfg.output_dir), model, optimizer, scheduler, total_steps, plan)
    if resume_dir is not None:
        run.start_step = _restore(run, resume_dir)
    if accelerator.is_main_process:
        _truncate_log(run.out / LOG_FILE, run.start_step)
    return run, processor, _micro_batches(run, rows, collate, run.start_step)


def _batch_plan(
    cfg: TrainConfig, rows: Any, actions: list[list[str]] | None, world: int
) -> tuple[BatchPlan | None, int]:
    """The global data order (None for a stream) and the number of optimisation steps.

    `actions` is the rows' actions column as `check_rows` read it (None for a stream).
    """
    if actions is None:  # a stream
        if cfg.max_steps is None:
            raise ConfigError("streaming data has no length: set max_steps")
        return None, cfg.max_steps
    if cfg.stage == "image-action":
        from liam_hf.data.collators import pair_index

        counts = frame_counts(rows)
        units = pair_index({"actions": actions, "num_frames": counts}, cfg.max_frames)
    else:
        units = list(range(len(rows)))
    lengths = None
    if cfg.group_by_length:
        lengths = [episode_length({"actions": a}, cfg.max_frames) for a in actions]
    plan = BatchPlan(units, cfg.batch_size, cfg.gradient_accumulation_steps, world, cfg.seed, lengths)
    return plan, cfg.max_steps or cfg.num_epochs * plan.steps_per_epoch


def _collator(
    cfg: TrainConfig,
    model: Any,
    processor: Any,
    rows: Any,
    accelerator: Any,
    plan: BatchPlan | None,
    total_steps: int,
) -> Any:
    """The stage's collator (episodes, with cached frozen-CLIP features where they pay off; or pairs)."""
    if cfg.stage == "image-action":
        return PairCollator(processor)
    features = None
    if cfg.stage == "train" and cfg.use_feature_cache != "never":
        from liam_hf.training.features import feature_lookup

        passes = None if plan is None else total_steps * plan.global_batch / len(plan.units)
        features = feature_lookup(cfg, model, processor, rows, accelerator, expected_passes=passes)
    return EpisodeCollator(
        processor,
        use_images=model.config.use_images if cfg.stage == "train" else True,
        use_map=model.config.use_map and cfg.stage == "train",
        map_object_classes=cfg.map_object_classes,
        max_frames=cfg.max_frames,
        features=features,
        with_labels=cfg.stage == "train",
    )


def _optimizer(cfg: TrainConfig, model: torch.nn.Module, total_steps: int) -> tuple[Any, Any]:
    """AdamW (no decay on biases, norms, temperatures) and its warm-up + cosine schedule."""
    trainable = [(n, p) for n, p in model.named_parameters() if p.requires_grad]
    if not trainable:
        raise ConfigError("the model has no trainable parameters")

    def decays(n: str, p: torch.nn.Parameter) -> bool:
        return p.ndim >= 2 and "temperature" not in n and "logit_scale" not in n

    optimizer = torch.optim.AdamW(
        [
            {"params": [p for n, p in trainable if decays(n, p)], "weight_decay": cfg.weight_decay},
            {"params": [p for n, p in trainable if not decays(n, p)], "weight_decay": 0.0},
        ],
        lr=cfg.learning_rate,
        betas=(cfg.adam_beta1, cfg.adam_beta2),
        eps=cfg.adam_epsilon,
        # torch's fused kernel (CPU and CUDA): about 5x faster than the per-tensor default on CPU for the
        # demo's many small tensors
        fused=all(p.device.type in ("cpu", "cuda") for _, p in trainable),
    )
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, cosine_lambda(total_steps, cfg.warmup_steps, cfg.min_learning_rate / cfg.learning_rate)
    )
    return optimizer, scheduler


def _restore(run: _Run, resume_dir: Path) -> int:
    """Load a checkpoint into the run (no pickle: liam_hf.training.checkpoint); returns its step."""
    state, _ = read_checkpoint(resume_dir)
    now = {"total_steps": run.total_steps, "plan": _plan_info(run.plan)}
    diffs = [f"{k}: checkpoint {state[k]!r} vs now {v!r}" for k, v in now.items() if state[k] != v]
    if diffs:
        raise CheckpointError(
            f"checkpoint {resume_dir} was trained on other data or another schedule; resuming would not "
            "continue it exactly. Differences: " + "; ".join(diffs)
        )
    load_training_state(resume_dir, state, run.saved, run.accelerator.process_index)
    logger.info("resumed from %s at step %d", resume_dir, state["step"])
    return int(state["step"])


def _micro_batches(run: _Run, rows: Any, collate: Any, start_step: int) -> Iterator[dict[str, torch.Tensor]]:
    """This process's micro-batches from `start_step` on (the plan's order, or the stream's)."""
    cfg, acc = run.cfg, run.accelerator
    pairs = cfg.stage == "image-action"
    if run.plan is not None:
        dataset = _PlanDataset(run.plan, rows, collate, acc.process_index, start_step, run.end_step, pairs)
        loader = torch.utils.data.DataLoader(
            dataset,
            batch_size=None,
            shuffle=False,
            num_workers=cfg.num_workers,
            generator=torch.Generator().manual_seed(cfg.seed),
        )
        return iter(loader)
    world = acc.num_processes
    shard = split_by_node(rows, rank=acc.process_index, world_size=world) if world > 1 else rows
    skip = start_step * cfg.gradient_accumulation_steps
    return _stream_micro_batches(shard, collate, cfg.batch_size, pairs, cfg.max_frames, skip=skip)


def _truncate_log(path: Path, start_step: int) -> None:
    """Keep the log lines of steps up to `start_step`.

    A killed run may have logged steps past its checkpoint.
    """
    if not path.exists():
        return
    kept = [line for line in path.read_text(encoding="utf-8").splitlines() if _log_step(line) <= start_step]
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("".join(line + "\n" for line in kept), encoding="utf-8")
    os.replace(tmp, path)


def _log_step(line: str) -> int:
    try:
        return int(json.loads(line)["step"])
    except (ValueError, KeyError, TypeError):  # a line cut short by a kill
        return 1 << 62


def _loop(run: _Run, batches: Iterator[dict[str, torch.Tensor]]) -> int:
    """Optimisation steps up to `run.end_step`, checkpointing every `save_steps` and at an early stop."""
    from tqdm.auto import tqdm

    cfg, acc = run.cfg, run.accelerator
    if cfg.log_with != "none":
        acc.init_trackers("liam", config=_hparams(cfg))
    step = run.start_step
    bar = tqdm(
        total=run.total_steps,
        initial=step,
        disable=tqdm_disable(acc.is_main_process and cfg.progress_bar),
        desc=f"{cfg.stage}",
        unit="step",
        dynamic_ncols=True,
    )
    run.model.train()
    saved_at = -1
    while step < run.end_step:
        micro = [_to_device(next(batches), acc.device) for _ in range(cfg.gradient_accumulation_steps)]
        forward = _action_step if cfg.stage == "train" else _contrastive_step
        step_loss, log, n_samples = forward(run, micro, step)
        _optimizer_step(run, log)
        step += 1
        _record(run, bar, step, float(step_loss), log, n_samples)
        if run.validator is not None and step % cfg.eval_steps == 0:
            _validate(run, step)
        if cfg.save_steps and step % cfg.save_steps == 0:
            _save_checkpoint(run, step)
            saved_at = step
    bar.close()
    if step < run.total_steps and saved_at != step:
        _save_checkpoint(run, step)
    return step


def _action_step(run: _Run, micro: list[dict[str, Any]], step: int) -> tuple[torch.Tensor, dict, int]:
    """Forward/backward of `train` over the micro-batches: losses normalised by the global batch's counts."""
    acc, config = run.accelerator, run.saved.model.config
    accum, world, rank = len(micro), acc.num_processes, acc.process_index
    sums_list = []
    for i, batch in enumerate(micro):
        ctx = acc.no_sync(run.model) if i < accum - 1 else contextlib.nullcontext()
        with ctx:
            _reseed(run.cfg.seed, step, rank * accum + i)
            outputs = run.model(**batch)
            sums = outputs.loss_sums
            sums_list.append({k: v.detach() for k, v in sums.items()})
            if i == 0:  # counts of the global batch are needed before the first backward
                counts = _global_counts(micro, run.saved.model, acc)
            loss = combine_losses(sums, counts, config) * world
            acc.backward(loss)
    step_loss = torch.stack([combine_losses(s, counts, config) for s in sums_list]).sum().detach()
    step_loss = acc.reduce(step_loss, reduction="sum")
    return step_loss, _loss_terms(sums_list, counts, acc), sum(int(b["action_ids"].shape[0]) for b in micro)


def _loss_terms(sums_list: list[dict[str, torch.Tensor]], counts: dict[str, torch.Tensor], acc: Any) -> dict:
    """Each unweighted loss term of the step, averaged over the global batch (logged as loss_<term>)."""
    names = sorted(sums_list[0])
    totals = acc.reduce(torch.stack([sum(s[n].float() for s in sums_list) for n in names]), reduction="sum")
    return {
        f"loss_{name}": float(total / counts[name]) if float(counts[name]) > 0 else 0.0
        for name, total in zip(names, totals, strict=True)
    }


def _contrastive_step(run: _Run, micro: list[dict[str, Any]], step: int) -> tuple[torch.Tensor, dict, int]:
    """Forward/backward of a pre-training stage: the mean of the micro-batches' contrastive losses."""
    acc = run.accelerator
    accum, rank, device = len(micro), acc.process_index, acc.device
    losses, i2a, t2i = [], [], []
    for i, batch in enumerate(micro):
        ctx = acc.no_sync(run.model) if i < accum - 1 else contextlib.nullcontext()
        with ctx:
            _reseed(run.cfg.seed, step, rank * accum + i)
            outputs = run.model(**batch)
            acc.backward(outputs.loss / accum)
        losses.append(outputs.loss.detach().float())
        if getattr(outputs, "i2a_accuracy", None) is not None:
            i2a.append(torch.as_tensor(outputs.i2a_accuracy, dtype=torch.float32).detach())
        if getattr(outputs, "t2i_accuracy", None) is not None:
            t2i.append(torch.as_tensor(outputs.t2i_accuracy, dtype=torch.float32).detach())
    step_loss = acc.reduce(torch.stack(losses).mean().to(device), reduction="mean")
    log: dict[str, float] = {}
    if i2a:
        log["i2a_accuracy"] = float(acc.reduce(torch.stack(i2a).mean().to(device), "mean"))
    if t2i:
        log["t2i_accuracy"] = float(acc.reduce(torch.stack(t2i).mean().to(device), "mean"))
    return step_loss, log, sum(int(b["action_ids"].shape[0]) for b in micro)


def _optimizer_step(run: _Run, log: dict[str, float]) -> None:
    """Clip, step the optimizer and the schedule, clear the gradients, keep the temperature in range."""
    if run.cfg.max_grad_norm is not None:
        grad_norm = run.accelerator.clip_grad_norm_(run.model.parameters(), run.cfg.max_grad_norm)
        log["grad_norm"] = float(grad_norm)
    run.optimizer.step()
    run.scheduler.step()
    run.optimizer.zero_grad(set_to_none=True)
    if hasattr(run.saved.model, "clamp_temperature"):
        run.saved.model.clamp_temperature()


def _record(run: _Run, bar: Any, step: int, loss: float, log: dict[str, float], n_samples: int) -> None:
    """Check the loss, then log the step: tracker, progress bar and one line of train_log.jsonl."""
    cfg, acc = run.cfg, run.accelerator
    run.samples_since += n_samples * acc.num_processes
    if not math.isfinite(loss):
        raise FloatingPointError(f"loss became {loss} at step {step}")
    log.update({"loss": loss, "lr": run.scheduler.get_last_lr()[0]})
    if step % cfg.logging_steps == 0 or step == run.end_step:
        now = time.perf_counter()
        log["samples_per_s"] = run.samples_since / max(now - run.t_last, 1e-9)
        run.t_last, run.samples_since = now, 0
        if cfg.log_with != "none":
            acc.log(log, step=step)
    bar.set_postfix(
        loss=f"{loss:.4f}",
        lr=f"{log['lr']:.2e}",
        **({"samples/s": f"{log['samples_per_s']:.1f}"} if "samples_per_s" in log else {}),
    )
    bar.update(1)
    if acc.is_main_process:
        with open(run.out / LOG_FILE, "a", encoding="utf-8") as fh:
            fh.write(json.dumps({"step": step, **log}) + "\n")


def _validate(run: _Run, step: int) -> None:
    """Validation metrics of step `step` (main process), logged as eval/<metric>.

    The best model kept in best/.
    """
    cfg, acc = run.cfg, run.accelerator
    if acc.is_main_process:
        metrics = run.validator(run.saved.model, run.processor)
        log = {f"eval/{name}": float(value) for name, value in metrics.items()}
        if cfg.log_with != "none":
            acc.log(log, step=step)
        with open(run.out / LOG_FILE, "a", encoding="utf-8") as fh:
            fh.write(json.dumps({"step": step, **log}) + "\n")
        score = float(metrics[cfg.metric_for_best_model])
        if score > run.best_metric:
            run.best_metric = score

            def save_best(folder: Path) -> None:
                _save_model(folder, run.saved.model, run.processor, cfg)
                best = {"step": step, "metric": cfg.metric_for_best_model, **metrics}
                (folder / BEST_FILE).write_text(json.dumps(best, indent=1) + "\n", encoding="utf-8")

            save_model_atomically(run.out / BEST_DIR, save_best)
    acc.wait_for_everyone()


def _best_so_far(out: Path, cfg: TrainConfig) -> float:
    """The best validation metric of the run being resumed (from best/eval_metrics.json), or -inf."""
    path = out / BEST_DIR / BEST_FILE
    if not path.is_file():
        return -math.inf
    try:
        return float(json.loads(path.read_text(encoding="utf-8"))[cfg.metric_for_best_model])
    except (ValueError, KeyError, TypeError) as exc:
        raise CheckpointError(f"{path}: not a validation record of this package ({exc})") from exc


def _save_checkpoint(run: _Run, step: int) -> None:
    """Checkpoint `step` atomically: the training state (safetensors + JSON) and the run config."""
    acc, cfg = run.accelerator, run.cfg
    state = {
        "step": step,
        "total_steps": run.total_steps,
        "world_size": acc.num_processes,
        "global_batch": cfg.batch_size * cfg.gradient_accumulation_steps * acc.num_processes,
        "scaler": run.saved.scaler is not None,
        "plan": _plan_info(run.plan),
    }
    write_checkpoint(
        run.out,
        step,
        lambda d: save_training_state(d, run.saved, acc.process_index, acc.is_main_process),
        state,
        config_to_dict(cfg),
        is_main=acc.is_main_process,
        barrier=acc.wait_for_everyone,
        keep=cfg.save_total_limit,
    )


def _save_model(folder: Path, model: Any, processor: Any, cfg: TrainConfig) -> None:
    """The final model folder's files: model, processor (with the remote code) and the run's config."""
    model.save_pretrained(folder)
    processor.save_pretrained(folder)
    save_config(cfg, folder / TRAINING_CONFIG_FILE)
    hub_data = hub_dataset_id(cfg.data_source)  # the card names Hub data only, never a local path
    card = make_model_card(
        model.config,
        pretraining=cfg.stage != "train",
        training_config=config_to_dict(cfg),
        datasets=[hub_data] if hub_data else None,
    )
    (folder / "README.md").write_text(card, encoding="utf-8")


def _reseed(seed: int, step: int, micro_index: int) -> None:
    """Seed dropout for micro-batch `micro_index` (global, over all processes) of step `step`.

    The same micro-batch gets the same randomness whatever the process layout, and a resumed run replays
    exactly.
    """
    torch.manual_seed((seed * 1_000_003 + step * 1009 + micro_index) % (2**63 - 1))


def _global_counts(
    micro: list[dict[str, torch.Tensor]], model: Any, accelerator: Any
) -> dict[str, torch.Tensor]:
    """Step counts of each loss term over every micro-batch of every process (the global batch).

    By the model's own rule (`loss_masks`); needed before the first backward, so read from the labels alone.
    """
    totals: dict[str, torch.Tensor] = {}
    for batch in micro:
        masks = model.loss_masks(batch["labels"], batch.get("object_labels"), batch.get("step_mask"))
        for name, mask in masks.items():
            totals[name] = totals.get(name, 0) + mask.sum()
    names = sorted(totals)
    counts = torch.stack([torch.as_tensor(totals[n], device=accelerator.device) for n in names]).float()
    counts = accelerator.reduce(counts, reduction="sum")
    return dict(zip(names, counts, strict=True))


def run_from_env() -> None:
    """Make each rank use one thread unless told otherwise (2 ranks on 2 cores)."""
    if "WORLD_SIZE" in os.environ and int(os.environ["WORLD_SIZE"]) > 1:
        os.environ.setdefault("OMP_NUM_THREADS", "1")
        torch.set_num_threads(int(os.environ["OMP_NUM_THREADS"]))
