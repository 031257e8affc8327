"""Action-history baselines (docs/design.md 5.3), fitted on train action sequences.

`HistoryBaseline(order=k)` predicts a_t from the k previous actions (a start symbol before a_0), backing off
to shorter histories when a history was never seen in training, down to the most frequent action overall.
`order=1` is the previous-action (bigram) baseline. Ties go to the smallest action id, so results are
deterministic. A model that does not beat these has learnt nothing from language, frames or maps.
"""

from __future__ import annotations

from collections import Counter, defaultdict
from collections.abc import Iterable, Sequence

from liam_hf.processing.processing_liam import NUM_REAL_ACTIONS, action_id

START = -1  # history symbol before the first action


def _ids(seq: Sequence[int | str], where: str) -> list[int]:
    out = []
    for i, a in enumerate(seq):
        out.append(action_id(a, f"{where} step {i}") if isinstance(a, str) else int(a))
    return out


def _argmax(counter: Counter) -> int:
    best = max(counter.values())
    return min(a for a, c in counter.items() if c == best)


class HistoryBaseline:
    """k-gram action predictor with back-off to shorter histories (k=1: previous action / bigram)."""

    def __init__(self, order: int = 1) -> None:
        if order < 1:
            raise ValueError(f"order must be >= 1, got {order}")
        self.order = order
        self.counts: dict[tuple[int, ...], Counter] = defaultdict(Counter)
        self.fitted = False

    @property
    def name(self) -> str:
        """Key under which results are reported."""
        return "previous_action" if self.order == 1 else f"last_{self.order}_actions"

    def _padded(self, seq: Sequence[int]) -> tuple[int, ...]:
        """`seq` after `order` START symbols.

        The history of length L before step t is then the slice ``padded[t + order - L : t + order]``:
        O(order) per step rather than a copy of the whole prefix (`python -m benchmarks.baseline_fit`).
        """
        return (START,) * self.order + tuple(seq)

    def fit(self, sequences: Iterable[Sequence[int | str]]) -> HistoryBaseline:
        """Count every history length 0..order on the given episodes' action sequences.

        An episode's (history, action) pairs are counted by `Counter.update` (in C), then grouped by history.
        """
        pairs: Counter = Counter()
        n = 0
        for e, seq in enumerate(sequences):
            ids = _ids(seq, f"train episode {e}")
            if ids and not (0 <= min(ids) and max(ids) < NUM_REAL_ACTIONS):
                t, a = next((t, a) for t, a in enumerate(ids) if not 0 <= a < NUM_REAL_ACTIONS)
                raise ValueError(f"train episode {e} step {t}: action id {a} is not a real action")
            padded, order = self._padded(ids), self.order
            for length in range(order + 1):
                histories = (padded[t + order - length : t + order] for t in range(len(ids)))
                pairs.update(zip(histories, ids, strict=True))
            n += len(ids)
        if n == 0:
            raise ValueError("cannot fit an action-history baseline on no actions")
        for (history, action), count in pairs.items():
            self.counts[history][action] += count
        self.fitted = True
        return self

    def predict_next(self, history: Sequence[int]) -> int:
        """Most likely next action after `history` (the actions so far), with back-off."""
        padded = self._padded(history[max(0, len(history) - self.order) :])
        return self._predict_at(padded, len(padded))

    def _predict_at(self, padded: tuple[int, ...], end: int) -> int:
        """The prediction from the actions before position `end` of a padded sequence (longest first)."""
        if not self.fitted:
            raise RuntimeError("fit the baseline first")
        for length in range(self.order, -1, -1):
            counter = self.counts.get(padded[end - length : end])
            if counter:
                return _argmax(counter)
        raise AssertionError("the empty history is always counted")

    def predict(self, sequence: Sequence[int | str]) -> list[int]:
        """Teacher-forced predictions: for each step t, the prediction from the true a_0..a_{t-1}."""
        padded = self._padded(_ids(sequence, "episode"))
        return [self._predict_at(padded, end) for end in range(self.order, len(padded))]
