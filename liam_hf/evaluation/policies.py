"""Closed-loop policies for the rollout loop, all batched over episodes run in lockstep.

Every policy sees the same thing: the trials of a batch, then at each step the observations of the
episodes still running, and answers one `Decision` (an action, plus an object class for interactions) per
running episode. `keep(positions)` tells it which episodes go on after a step (the others have ended).

- `LiamPolicy`: LiamAgent on the model's key/value cache, greedy or sampled at a temperature.
- `ExpertPolicy`: replays the trial's recorded expert actions and objects (the upper bound: 100% success).
- `RandomPolicy`: uniform over the 13 real actions, a uniform object class for interactions (near 0%).
- `HistoryPolicy`: the action-history n-gram (HistoryBaseline, fitted on train) fed its own actions, with
  the object class most frequent in train for the chosen action (blind to language and pixels).
"""

from __future__ import annotations

from collections import Counter, defaultdict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from liam_hf.data.instructions import instruction_of
from liam_hf.evaluation.baselines import HistoryBaseline
from liam_hf.processing.processing_liam import (
    ACTIONS,
    INTERACTION_ACTIONS,
    NO_OBJECT,
    NUM_REAL_ACTIONS,
    OBJECTS,
    STOP_ACTION,
    action_id,
)
from liam_hf.synthetic.env import OBS_FRAME, OBS_MAP


@dataclass(frozen=True)
class Decision:
    """One step's choice: an action name (the 13 real actions) and, for interactions, an object class."""

    action: str
    object: str | None = None


@dataclass(frozen=True)
class Trial:
    """What a rollout needs to know of one trial.

    Args:
        trial_id: the trial's key (its folder relative to the split, as the reader's `trial` column).
        task_id: ALFRED's task id (the trial folder name), the leaderboard's key.
        task_type: ALFRED task type, for the per-type metrics.
        split: the split it comes from.
        expert_actions: the recorded actions, ending with `<<stop>>`.
        expert_objects: the recorded object class of each step (None where no object).
        env_trial: what the environment's `reset(options={"trial": ...})` takes for it.
    """

    trial_id: str
    task_id: str
    task_type: str
    split: str
    expert_actions: tuple[str, ...]
    expert_objects: tuple[str | None, ...]
    env_trial: Any = field(default=None, compare=False)

    @property
    def expert_length(self) -> int:
        """ALFRED's path-length weight: the expert's low actions, `<<stop>>` not counted."""
        return sum(a != STOP_ACTION for a in self.expert_actions)


class BatchPolicy:
    """Base class: per-episode state in `self.state` (one entry per running episode, batch order)."""

    name = "policy"
    #: The costly observation keys the policy reads (of the frame and the map): the rollout's environments
    #: compute only these, besides the instruction.
    reads: tuple[str, ...] = ()

    def __init__(self) -> None:
        self.state: list[Any] = []

    def start(self, trials: Sequence[Trial], observations: Sequence[Mapping[str, Any]]) -> None:
        """Begin a batch of episodes (one trial and first observation each)."""
        self.state = [self._start_one(t, o) for t, o in zip(trials, observations, strict=True)]

    def _start_one(self, trial: Trial, observation: Mapping[str, Any]) -> Any:
        return None

    def act(self, observations: Sequence[Mapping[str, Any]]) -> list[Decision]:
        """Decide the next step of every running episode."""
        raise NotImplementedError

    def keep(self, positions: Sequence[int]) -> None:
        """Keep the episodes at `positions` of the current batch, in that order."""
        self.state = [self.state[p] for p in positions]

    def steps_left(self) -> list[int] | None:
        """Steps each running episode can still take (None: no limit of the policy's own)."""
        return None


class ExpertPolicy(BatchPolicy):
    """Replays each trial's recorded expert actions and objects."""

    name = "expert"

    def _start_one(self, trial: Trial, observation: Mapping[str, Any]) -> list:
        return [0, trial]

    def act(self, observations: Sequence[Mapping[str, Any]]) -> list[Decision]:
        """The expert's next recorded action (and object) of every episode."""
        out = []
        for entry in self.state:
            t, trial = entry
            if t >= len(trial.expert_actions):
                raise RuntimeError(f"trial {trial.trial_id}: the expert's {t} recorded actions are used up")
            action, obj = trial.expert_actions[t], trial.expert_objects[t]
            out.append(Decision(action, obj if action in INTERACTION_ACTIONS else None))
            entry[0] = t + 1
        return out


class RandomPolicy(BatchPolicy):
    """Uniform over the 13 real actions (`<<stop>>` included).

    A uniform object class (NoObject excluded) for interactions. Each episode has its own generator seeded by
    (seed, trial id), so results do not depend on the batching.
    """

    name = "random"

    def __init__(self, seed: int = 0) -> None:
        super().__init__()
        self.seed = seed
        self._classes = [o for o in OBJECTS if o != NO_OBJECT]

    def _start_one(self, trial: Trial, observation: Mapping[str, Any]) -> np.random.Generator:
        key = [self.seed, *trial.trial_id.encode()]
        return np.random.default_rng(key)

    def act(self, observations: Sequence[Mapping[str, Any]]) -> list[Decision]:
        """A uniform action of every episode, with a uniform object class for an interaction."""
        out = []
        for rng in self.state:
            action = ACTIONS[int(rng.integers(NUM_REAL_ACTIONS))]
            obj = (
                self._classes[int(rng.integers(len(self._classes)))]
                if action in INTERACTION_ACTIONS
                else None
            )
            out.append(Decision(action, obj))
        return out


class HistoryPolicy(BatchPolicy):
    """The k-gram action-history baseline fed its own actions.

    The object is the most frequent train object class of the chosen action (of all interactions when that
    action never occurs in train).
    """

    def __init__(self, baseline: HistoryBaseline, object_for: Mapping[str, str]) -> None:
        super().__init__()
        self.baseline = baseline
        self.object_for = dict(object_for)
        self.name = baseline.name

    @classmethod
    def fit(
        cls, actions: Sequence[Sequence[str]], objects: Sequence[Sequence[str | None]], order: int
    ) -> HistoryPolicy:
        """Fit the n-gram on train action sequences and count the object class of every interaction."""
        counts: dict[str, Counter] = defaultdict(Counter)
        overall: Counter = Counter()
        for e, (seq, objs) in enumerate(zip(actions, objects, strict=True)):
            if len(seq) != len(objs):
                raise ValueError(f"train episode {e}: {len(seq)} actions but {len(objs)} objects")
            for t, (a, o) in enumerate(zip(seq, objs, strict=True)):
                name = ACTIONS[action_id(a, f"train episode {e} step {t}")]
                if name in INTERACTION_ACTIONS and o:
                    counts[name][o] += 1
                    overall[o] += 1
        if not overall:
            raise ValueError("the train split has no interaction with an object to count object classes on")

        def most(counter: Counter) -> str:
            best = max(counter.values())
            return min(o for o, c in counter.items() if c == best)

        object_for = {a: most(counts[a] or overall) for a in sorted(INTERACTION_ACTIONS)}
        return cls(HistoryBaseline(order).fit(actions), object_for)

    def _start_one(self, trial: Trial, observation: Mapping[str, Any]) -> list[int]:
        return []

    def act(self, observations: Sequence[Mapping[str, Any]]) -> list[Decision]:
        """The baseline's next action of every episode (fed its own history) with that action's object."""
        out = []
        for history in self.state:
            chosen = self.baseline.predict_next(history)
            history.append(chosen)
            action = ACTIONS[chosen]
            out.append(Decision(action, self.object_for.get(action)))
        return out


class LiamPolicy(BatchPolicy):
    """LiamAgent batched over the episodes (its own previous actions fed back), on the key/value cache.

    With `evade_obstructions`, an action after which the frame did not change (a blocked move, an
    interaction that failed: the environment leaves the frame as it was) is ruled out at the next step,
    which takes the model's best other action (MOCA's obstruction evasion); the ruled-out actions add up
    while the frame stays the same. The action taken is what the model is fed as the previous action.
    Without it, the agent's own choice is taken and fed back.

    Args:
        agent: a LiamAgent (greedy, or sampling with its temperature and seed).
        name: the key its results are reported under.
        evade_obstructions: rule out the action that left the frame unchanged (needs a model that reads
            frames).
    """

    def __init__(self, agent: Any, name: str = "liam", evade_obstructions: bool = False) -> None:
        super().__init__()
        self.agent = agent
        self.name = name
        config = agent.model.config
        self._use_images, self._use_map = bool(config.use_images), bool(config.use_map)
        if evade_obstructions and not self._use_images:
            raise ValueError("evade_obstructions compares frames; this model has use_images=False")
        self.evade = evade_obstructions
        self.reads = (OBS_FRAME,) * self._use_images + (OBS_MAP,) * self._use_map

    def start(self, trials: Sequence[Trial], observations: Sequence[Mapping[str, Any]]) -> None:
        """Start the agent on the instruction of every episode."""
        self.agent.reset_batch([instruction_of(o) for o in observations])
        self.state = [_Evasion() for _ in observations]

    def act(self, observations: Sequence[Mapping[str, Any]]) -> list[Decision]:
        """The agent's action and object of every episode, from the frame and map the model reads."""
        frames = [o[OBS_FRAME] for o in observations] if self._use_images else None
        maps = [o[OBS_MAP] for o in observations] if self._use_map else None
        taken = [e.taken for e in self.state] if self.evade and self.agent.step > 0 else None
        steps = self.agent.act_batch(frames, maps, taken)
        out = []
        for p, step in enumerate(steps):
            action = step.action
            if self.evade:
                action = ACTIONS[self.state[p].choose(frames[p], step)]
            out.append(Decision(action, step.object if action in INTERACTION_ACTIONS else None))
        return out

    def keep(self, positions: Sequence[int]) -> None:
        """Keep only the episodes at `positions` (finished ones are dropped)."""
        self.agent.keep(positions)
        super().keep(positions)

    def steps_left(self) -> list[int]:
        """Steps each episode can still take within the model's max_position_embeddings."""
        return self.agent.steps_left()


class _Evasion:
    """One episode's obstruction evasion: the last frame, the action taken after it, the actions ruled out."""

    def __init__(self) -> None:
        self.frame: Any = None
        self.taken: int | None = None
        self.ruled_out: set[int] = set()

    def choose(self, frame: Any, step: Any) -> int:
        """The action id to take now: the model's, or its best other one if the frame did not change."""
        if self.frame is not None and np.array_equal(np.asarray(frame), np.asarray(self.frame)):
            self.ruled_out.add(self.taken)
        else:
            self.ruled_out.clear()
        choice = step.action_id
        if choice in self.ruled_out:
            logits = step.action_logits[:NUM_REAL_ACTIONS].clone()
            logits[sorted(self.ruled_out)] = -float("inf")
            choice = int(logits.argmax())
        self.frame, self.taken = frame, choice
        return choice


__all__ = [
    "BatchPolicy",
    "Decision",
    "ExpertPolicy",
    "HistoryPolicy",
    "LiamPolicy",
    "RandomPolicy",
    "Trial",
]
