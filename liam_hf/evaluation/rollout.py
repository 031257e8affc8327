"""Closed-loop rollouts: policies act in the synthetic ALFRED environment, their own actions fed back.

`run_policy` steps a batch of environments in lockstep (the policy, LIAM included, batched over the
episodes of the batch; finished episodes leave the batch), batch after batch, with a progress bar. Each
episode becomes an `EpisodeRecord`; `success_metrics` aggregates them as ALFRED's evaluation does:

- success rate (SR): the share of episodes whose goal is satisfied when the episode ends;
- goal-condition rate (GC): goal conditions met over goal conditions in total, summed over episodes;
- path-length-weighted SR and GC: each episode's score times `L* / max(L*, L)` (L* the expert's number of
  low actions, L the agent's), weighted by L* and divided by the sum of L*;
- episodes whose goal already held at the start (`goal_met_at_start`: a generated trial whose goal another
  instance satisfies, which ALFRED's sampler refuses) are counted, and the SR without them is reported
  beside the SR of all episodes (`success_rate_goal_unmet_at_start`).

L counts the actions the agent executed, failed ones included, `<<stop>>` not counted (as ALFRED's `t`).
An episode ends at `<<stop>>`, after the environment's failure limit (10) or step limit (1,000), or when
the model's position table is full (`end: "model_context"`); its goal is checked in the state it ends in.

`rollouts.json` (`ROLLOUTS_FORMAT`, written by `write_rollouts`) is read by the viewer; its layout:

    {"format": "liam-rollouts/1",
     "settings": {...},                      # what produced it (data source, splits, sampling, limits)
     "results": {split: {policy: {"metrics": {<success_metrics>}, "episodes": [<episode>, ...]}}}}

and each episode (`EpisodeRecord.to_json`):

    {"trial_id": "<task>/<trial>", "task_id": str, "task_type": str, "split": str, "policy": str,
     "actions": [str, ...],                  # executed actions in order, the final "<<stop>>" included
     "objects": [str | null, ...],           # the object class of each action (null: no interaction)
     "failures": [{"step": int, "action": str, "object": str | null, "reason": str}, ...],
     "goal_conditions_met": int, "goal_conditions_total": int, "success": bool,
     "goal_met_at_start": bool,              # every goal condition held before the first action
     "path_length": int,                     # L: executed actions, failures included, "<<stop>>" excluded
     "expert_length": int,                   # L*: the expert's actions, "<<stop>>" excluded
     "end": "stop" | "failures" | "max_steps" | "model_context"}
"""

from __future__ import annotations

import functools
import json
import os
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from liam_hf.config_files import tqdm_disable
from liam_hf.evaluation.config import MODEL_POLICIES, RolloutConfig
from liam_hf.evaluation.policies import (
    BatchPolicy,
    Decision,
    ExpertPolicy,
    HistoryPolicy,
    LiamPolicy,
    RandomPolicy,
    Trial,
)
from liam_hf.processing.processing_liam import STOP_ACTION
from liam_hf.synthetic.env import MAX_FAILURES, MAX_STEPS, OBS_ALWAYS, OBS_FRAME, OBS_MAP, SyntheticAlfredEnv

ROLLOUTS_FORMAT = "liam-rollouts/1"
END_REASONS = ("stop", "failures", "max_steps", "model_context")

#: Keys of the environment's `info` the loop reads (liam_hf.synthetic's SyntheticAlfredEnv).
INFO_OK, INFO_ERROR, INFO_FAILURES = "action_success", "error", "failures"
INFO_MET, INFO_TOTAL, INFO_SUCCESS = "goal_conditions_met", "goal_conditions_total", "success"
INFO_MET_AT_START = "goal_met_at_start"


@dataclass
class EpisodeRecord:
    """One closed-loop episode (see the module docstring for the JSON layout)."""

    trial_id: str
    task_id: str
    task_type: str
    split: str
    policy: str
    expert_length: int
    actions: list[str] = field(default_factory=list)
    objects: list[str | None] = field(default_factory=list)
    failures: list[dict[str, Any]] = field(default_factory=list)
    goal_conditions_met: int = 0
    goal_conditions_total: int = 0
    success: bool = False
    goal_met_at_start: bool = False
    end: str = ""

    @property
    def path_length(self) -> int:
        """L: actions executed, failed ones included, `<<stop>>` not counted."""
        return sum(a != STOP_ACTION for a in self.actions)

    @property
    def goal_condition_rate(self) -> float:
        """Goal conditions met at the end, as a fraction of the trial's total (0 without conditions)."""
        return self.goal_conditions_met / self.goal_conditions_total if self.goal_conditions_total else 0.0

    @property
    def path_weight(self) -> float:
        """`L* / max(L*, L)`: 1 for a path no longer than the expert's."""
        return self.expert_length / max(self.expert_length, self.path_length, 1)

    def to_json(self) -> dict[str, Any]:
        """The record as JSON-ready values, with its path length."""
        out = asdict(self)
        out["path_length"] = self.path_length
        return out


def _rates(records: Sequence[EpisodeRecord]) -> dict[str, float]:
    n = len(records)
    weight = sum(r.expert_length for r in records)
    total = sum(r.goal_conditions_total for r in records)
    unmet = [r for r in records if not r.goal_met_at_start]
    return {
        "num_episodes": n,
        "success_rate": sum(r.success for r in records) / n if n else 0.0,
        "goal_condition_rate": sum(r.goal_conditions_met for r in records) / total if total else 0.0,
        "plw_success_rate": (
            sum(float(r.success) * r.path_weight * r.expert_length for r in records) / weight
            if weight
            else 0.0
        ),
        "plw_goal_condition_rate": (
            sum(r.goal_condition_rate * r.path_weight * r.expert_length for r in records) / weight
            if weight
            else 0.0
        ),
        "goal_met_at_start": sum(r.goal_met_at_start for r in records),
        "success_rate_goal_unmet_at_start": (sum(r.success for r in unmet) / len(unmet) if unmet else 0.0),
        "mean_path_length": sum(r.path_length for r in records) / n if n else 0.0,
        "mean_expert_length": weight / n if n else 0.0,
    }


def success_metrics(records: Sequence[EpisodeRecord]) -> dict[str, Any]:
    """ALFRED's SR, GC and their path-length-weighted versions (fractions in [0, 1]).

    Overall and per task type, plus mean path lengths and how the episodes ended.
    """
    out: dict[str, Any] = _rates(records)
    out["ends"] = {reason: sum(r.end == reason for r in records) for reason in END_REASONS}
    by_type: dict[str, list[EpisodeRecord]] = {}
    for r in records:
        by_type.setdefault(r.task_type, []).append(r)
    out["per_task_type"] = {t: _rates(rs) for t, rs in sorted(by_type.items())}
    return out


def _chunks(items: Sequence[Any], size: int) -> Iterator[Sequence[Any]]:
    for start in range(0, len(items), size):
        yield items[start : start + size]


def _apply(record: EpisodeRecord, decision: Decision, step: int, result: tuple, max_failures: int) -> bool:
    """Record one environment step; True when the episode has ended."""
    _, _, terminated, truncated, info = result
    record.actions.append(decision.action)
    record.objects.append(decision.object)
    if not info[INFO_OK]:
        record.failures.append(
            {
                "step": step,
                "action": decision.action,
                "object": decision.object,
                "reason": str(info.get(INFO_ERROR) or ""),
            }
        )
    record.goal_conditions_met = int(info[INFO_MET])
    record.goal_conditions_total = int(info[INFO_TOTAL])
    record.success = bool(info[INFO_SUCCESS])
    if decision.action == STOP_ACTION:
        record.end = "stop"
    elif terminated or truncated:
        record.end = "failures" if int(info[INFO_FAILURES]) >= max_failures else "max_steps"
    return bool(terminated or truncated)


def _run_batch(
    policy: BatchPolicy, trials: Sequence[Trial], envs: Sequence[Any], seed: int, on_done: Callable[[], None]
) -> list[EpisodeRecord]:
    """Run one batch of trials in lockstep to the end of every episode."""
    records = [
        EpisodeRecord(t.trial_id, t.task_id, t.task_type, t.split, policy.name, t.expert_length)
        for t in trials
    ]
    # the last batch may be smaller than the pool of environments: its trials take the first ones
    observations = []
    for env, t, record in zip(envs, trials, records, strict=False):
        observation, info = env.reset(seed=seed, options={"trial": t.env_trial})
        observations.append(observation)
        record.goal_met_at_start = bool(info.get(INFO_MET_AT_START, False))
    policy.start(trials, observations)
    running = list(range(len(trials)))
    step = 0
    while running:
        limits = policy.steps_left()
        if limits is not None:
            for p in [p for p, left in enumerate(limits) if left < 1]:
                records[running[p]].end = "model_context"
        going = [p for p in range(len(running)) if not records[running[p]].end]
        if len(going) < len(running):
            for _ in range(len(running) - len(going)):
                on_done()
            policy.keep(going)
            running = [running[p] for p in going]
            if not running:
                break
        decisions = policy.act([observations[i] for i in running])
        keep = []
        for p, (i, decision) in enumerate(zip(running, decisions, strict=True)):
            result = envs[i].step({"action": decision.action, "object": decision.object})
            observations[i] = result[0]
            if _apply(records[i], decision, step, result, getattr(envs[i], "max_failures", MAX_FAILURES)):
                on_done()
            else:
                keep.append(p)
        if len(keep) < len(running):
            policy.keep(keep)
            running = [running[p] for p in keep]
        step += 1
    return records


def run_policy(
    policy: BatchPolicy,
    trials: Sequence[Trial],
    make_env: Callable[[], Any],
    *,
    num_envs: int = 16,
    seed: int = 0,
    progress_bar: bool = True,
    description: str | None = None,
) -> list[EpisodeRecord]:
    """Roll `policy` out on every trial, `num_envs` environments at a time.

    One batch of the policy each; returns the episode records in the trials' order.
    """
    from tqdm.auto import tqdm

    if num_envs < 1:
        raise ValueError(f"num_envs must be >= 1; got {num_envs}")
    envs = [make_env() for _ in range(min(num_envs, len(trials)))]
    records: list[EpisodeRecord] = []
    with tqdm(
        total=len(trials), desc=description or policy.name, unit="episode", disable=tqdm_disable(progress_bar)
    ) as bar:
        for batch in _chunks(trials, num_envs):
            records += _run_batch(policy, batch, envs, seed, lambda: bar.update(1))
    for env in envs:
        env.close()
    return records


# --- output -------------------------------------------------------------------------------------


def _pct(x: float) -> str:
    return f"{100 * x:.1f}"


def rollout_table(results: Mapping[str, Mapping[str, Mapping[str, Any]]]) -> str:
    """Markdown tables (in %).

    Per split, SR / GC / PLW SR / PLW GC and mean path length of every policy, then SR / GC per task type.
    """
    lines: list[str] = []
    for split, by_policy in results.items():
        policies = list(by_policy)
        first = by_policy[policies[0]]["metrics"]
        met_at_start = first.get("goal_met_at_start", 0)
        lines += [
            (
                f"**{split}** ({first['num_episodes']} episodes, {met_at_start} of them with the goal "
                "already met at the start; SR = success rate, SR* = SR of the others, GC = goal-condition "
                "rate, PLW = path-length weighted, in %)"
            ),
            "",
            "| policy | SR | SR* | GC | PLW SR | PLW GC | path length (expert) |",
            "|---|---:|---:|---:|---:|---:|---:|",
        ]
        for name in policies:
            m = by_policy[name]["metrics"]
            lines.append(
                f"| {name} | {_pct(m['success_rate'])} | "
                f"{_pct(m.get('success_rate_goal_unmet_at_start', 0))} | {_pct(m['goal_condition_rate'])} | "
                f"{_pct(m['plw_success_rate'])} | {_pct(m['plw_goal_condition_rate'])} | "
                f"{m['mean_path_length']:.1f} ({m['mean_expert_length']:.1f}) |"
            )
        task_types = sorted({t for p in policies for t in by_policy[p]["metrics"]["per_task_type"]})
        lines += ["", "| task type | n | " + " | ".join(f"{p} SR / GC" for p in policies) + " |"]
        lines.append("|---|---:|" + "---:|" * len(policies))
        for task_type in task_types:
            cells, n = [], 0
            for p in policies:
                m = by_policy[p]["metrics"]["per_task_type"].get(task_type)
                n = max(n, m["num_episodes"] if m else 0)
                cells.append(f"{_pct(m['success_rate'])} / {_pct(m['goal_condition_rate'])}" if m else "-")
            lines.append(f"| {task_type} | {n} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def rollout_results(records_by_split: Mapping[str, Mapping[str, Sequence[EpisodeRecord]]]) -> dict[str, Any]:
    """{split: {policy: {"metrics": ..., "episodes": [...]}}} from the records."""
    return {
        split: {
            name: {"metrics": success_metrics(records), "episodes": [r.to_json() for r in records]}
            for name, records in by_policy.items()
        }
        for split, by_policy in records_by_split.items()
    }


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_rollouts(results: Mapping[str, Any], settings: Mapping[str, Any], output_dir: str | Path) -> Path:
    """Write rollouts.json and rollouts.md into `output_dir`; each file appears only when complete."""
    out = Path(output_dir)
    out.mkdir(parents=True, exist_ok=True)
    payload = {"format": ROLLOUTS_FORMAT, "settings": dict(settings), "results": results}
    _write_atomic(out / "rollouts.json", json.dumps(payload, indent=1) + "\n")
    _write_atomic(out / "rollouts.md", rollout_table(results))
    return out / "rollouts.json"


# --- `liam rollout` ---------------------------------------------------------------------------------


def load_trials(data_source: str, split: str, max_episodes: int | None = None) -> list[Trial]:
    """The trials of a split of a synthetic ALFRED folder, with their expert plans.

    One per trial, annotation 0, as the environment plays them; refuses Parquet / Hub sources and splits
    without plans.
    """
    from liam_hf.data.alfred import resolve_raw_root
    from liam_hf.data.errors import DataError
    from liam_hf.data.rows import load_rows

    root = resolve_raw_root(data_source)
    if root is None:
        raise DataError(
            f"data_source {data_source}: not an ALFRED json_2.1.0 folder; rollouts run in the synthetic "
            "environment, on trials written by the synthetic generator (`liam demo` or generate_synthetic.py)"
        )
    rows = load_rows(data_source, split, annotations="first", max_episodes=max_episodes)
    rows = rows.select_columns(["trial", "task_id", "task_type", "actions", "objects"])
    trials = []
    for row in rows:
        if not row["actions"]:
            raise DataError(
                f"{data_source} split {split!r}, trial {row['trial']}: no expert plan (a tests split?); "
                "rollouts need train / valid trials"
            )
        trials.append(
            Trial(
                trial_id=row["trial"],
                task_id=row["task_id"],
                task_type=row["task_type"],
                split=split,
                expert_actions=tuple(row["actions"]),
                expert_objects=tuple(row["objects"]),
                env_trial=root / split / row["trial"],
            )
        )
    return trials


def _policies(cfg: RolloutConfig, model: Any, processor: Any) -> list[BatchPolicy]:
    """The configured policies, in the order of cfg.policies (the n-gram ones fitted on the train split)."""
    from liam_hf.agent import LiamAgent
    from liam_hf.data.rows import load_rows

    out: list[BatchPolicy] = []
    for name in cfg.policies:
        if name in MODEL_POLICIES:
            agent = LiamAgent(
                model, processor, do_sample=cfg.sample, temperature=cfg.temperature, seed=cfg.seed
            )
            out.append(LiamPolicy(agent, name, evade_obstructions=name == "liam_evade"))
        elif name == "expert":
            out.append(ExpertPolicy())
        elif name == "random":
            out.append(RandomPolicy(seed=cfg.seed))
        else:
            train = load_rows(cfg.data_source, cfg.train_split, annotations="first")
            train = train.select_columns(["actions", "objects"])
            actions, objects = list(train["actions"]), list(train["objects"])
            out += [HistoryPolicy.fit(actions, objects, order) for order in cfg.ngram_orders]
    return out


def rollout(cfg: RolloutConfig) -> dict[str, Any]:
    """Run `liam rollout`.

    Every policy on every split; writes rollouts.json and rollouts.md into cfg.output_dir and returns {split:
    {policy: {"metrics", "episodes"}}}.
    """
    from liam_hf.loading import CheckpointError, load_model

    cfg.validate()
    trials = {split: load_trials(cfg.data_source, split, cfg.max_episodes) for split in cfg.splits}
    model = processor = None
    classes: list[str] = list(cfg.map_object_classes or [])
    if set(MODEL_POLICIES) & set(cfg.policies):
        kind, model, processor, train_cfg = load_model(cfg.model_path)
        if kind != "action":
            raise CheckpointError(
                f"model_path {cfg.model_path} is a pre-training model; `liam rollout` needs a trained "
                "LiamForActionPrediction (the output of `liam train`)"
            )
        if cfg.map_object_classes is None:
            classes = list(train_cfg.get("map_object_classes", []))

    def make_env(reads: tuple[str, ...] = (OBS_FRAME, OBS_MAP)) -> SyntheticAlfredEnv:
        """An environment computing what a policy reading `reads` needs (and the instruction)."""
        return SyntheticAlfredEnv(map_object_classes=classes, observation_keys=OBS_ALWAYS + reads)

    for split_trials in trials.values():  # a trial the environment cannot play fails here, not later
        make_env().reset(options={"trial": split_trials[0].env_trial})
    records: dict[str, dict[str, list[EpisodeRecord]]] = {}
    for policy in _policies(cfg, model, processor):
        for split, split_trials in trials.items():
            records.setdefault(split, {})[policy.name] = run_policy(
                policy,
                split_trials,
                functools.partial(make_env, policy.reads),
                num_envs=cfg.num_envs,
                seed=cfg.seed,
                progress_bar=cfg.progress_bar,
                description=f"{policy.name} on {split}",
            )
    results = rollout_results(records)
    settings = {
        **asdict(cfg),
        "map_object_classes": classes,
        "max_failures": MAX_FAILURES,
        "max_steps": MAX_STEPS,
    }
    write_rollouts(results, settings, cfg.output_dir)
    return results


__all__ = [
    "END_REASONS",
    "ROLLOUTS_FORMAT",
    "EpisodeRecord",
    "load_trials",
    "rollout",
    "rollout_results",
    "rollout_table",
    "run_policy",
    "success_metrics",
    "write_rollouts",
]
