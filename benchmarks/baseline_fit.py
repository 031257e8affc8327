"""The action-history baselines' histories read in O(order), against the prefix copy before, one run.

`HistoryBaseline` counts, for every step t of every train episode and every history length up to its order,
the actions before t. Before this change each history was cut from a START-padded copy of the whole prefix
(O(t) per step, O(T^2) per episode, and the same in teacher-forced prediction); now it reads only the actions
it keeps. `liam evaluate` fits the three default baselines (orders 1, 3, 5) on every train annotation and
predicts every step of each evaluated split. Timed interleaved in one process, on random actions with the
real ALFRED train trials' lengths (6,574 trials, one sequence each; `liam evaluate` fits on each of the
21,025 annotations): fitting the three baselines, and their teacher-forced predictions on the first 821
sequences (the size of valid_unseen); counts and predictions are checked equal.

    python -m benchmarks.baseline_fit [--repeats 3] [--json FILE]
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

from benchmarks.common import alfred_train_lengths, benchmark_main, cpu_description, interleaved
from liam_hf.evaluation.baselines import START, HistoryBaseline, _argmax, _ids

ORDERS = (1, 3, 5)  # `liam evaluate`'s default baseline_orders
PREDICTED_SEQUENCES = 821


class PrefixCopyBaseline(HistoryBaseline):
    """`HistoryBaseline` before this change: each history cut from a padded copy of the whole prefix."""

    def _history(self, seq: Sequence[int], t: int, length: int) -> tuple[int, ...]:
        padded = [START] * self.order + list(seq[:t])
        return tuple(padded[len(padded) - length :]) if length else ()

    def fit(self, sequences: Iterable[Sequence[int | str]]) -> PrefixCopyBaseline:
        for e, seq in enumerate(sequences):
            ids = _ids(seq, f"train episode {e}")
            for t, a in enumerate(ids):
                for length in range(self.order + 1):
                    self.counts[self._history(ids, t, length)][a] += 1
        self.fitted = True
        return self

    def predict_next(self, history: Sequence[int]) -> int:
        t = len(history)
        for length in range(self.order, -1, -1):
            counter = self.counts.get(self._history(history, t, length))
            if counter:
                return _argmax(counter)
        raise AssertionError("the empty history is always counted")

    def predict(self, sequence: Sequence[int | str]) -> list[int]:
        ids = _ids(sequence, "episode")
        return [self.predict_next(ids[:t]) for t in range(len(ids))]


def measure(repeats: int) -> dict[str, Any]:
    """Seconds to fit and to predict with both, interleaved, and whether their results are equal."""
    rng = np.random.default_rng(0)
    sequences = [rng.integers(0, 12, n).tolist() for n in alfred_train_lengths()]
    predicted = sequences[:PREDICTED_SEQUENCES]
    kinds = {"prefix_copy": PrefixCopyBaseline, "windowed": HistoryBaseline}
    fitted: dict[str, list[HistoryBaseline]] = {}

    def fit(name: str) -> None:
        fitted[name] = [kinds[name](order).fit(sequences) for order in ORDERS]

    def predict(name: str) -> list[list[list[int]]]:
        return [[b.predict(s) for s in predicted] for b in fitted[name]]

    fit_s = interleaved({name: lambda n=name: fit(n) for name in kinds}, repeats)
    predict_s = interleaved({name: lambda n=name: predict(n) for name in kinds}, repeats)
    same_counts = all(dict(a.counts) == dict(b.counts) for a, b in zip(*fitted.values(), strict=True))
    return {
        "sequences": len(sequences),
        "steps": int(sum(len(s) for s in sequences)),
        "fit_s": {name: round(s, 3) for name, s in fit_s.items()},
        "fit_speedup": round(fit_s["prefix_copy"] / fit_s["windowed"], 2),
        "predict_s": {name: round(s, 3) for name, s in predict_s.items()},
        "predict_speedup": round(predict_s["prefix_copy"] / predict_s["windowed"], 2),
        "same_counts": same_counts,
        "same_predictions": predict("prefix_copy") == predict("windowed"),
        "cpu": cpu_description(),
    }


def main(argv: list[str] | None = None) -> int:
    return benchmark_main(__doc__, measure, argv, repeats=3)


if __name__ == "__main__":
    raise SystemExit(main())
