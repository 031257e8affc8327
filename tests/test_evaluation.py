"""Metrics, action-history baselines and the results report on hand-made cases (docs/design.md 5.3)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from liam_hf.processing.processing_liam import ACTION_TO_ID

from liam_hf.evaluation.baselines import START, HistoryBaseline
from liam_hf.evaluation.evaluate import baseline_metrics
from liam_hf.evaluation.metrics import (
    action_metrics,
    change_accuracies,
    change_steps,
    confusion_matrix,
    save_confusion_matrix,
)
from liam_hf.evaluation.report import results_table, write_results

MOVE, LEFT, RIGHT, PICK, STOP = (
    ACTION_TO_ID[a] for a in ("MoveAhead_25", "RotateLeft_90", "RotateRight_90", "PickupObject", "<<stop>>")
)


def test_accuracy_and_macro_f1_by_hand():
    # truth: M M L S ; pred: M L L S
    m = action_metrics([MOVE, MOVE, LEFT, STOP], [MOVE, LEFT, LEFT, STOP])
    assert m["accuracy"] == pytest.approx(0.75)
    # MoveAhead: P=1, R=1/2, F1=2/3 ; RotateLeft: P=1/2, R=1, F1=2/3 ; stop: 1
    assert m["per_class"]["MoveAhead_25"]["f1"] == pytest.approx(2 / 3)
    assert m["per_class"]["RotateLeft_90"]["precision"] == pytest.approx(0.5)
    assert m["per_class"]["RotateLeft_90"]["recall"] == pytest.approx(1.0)
    assert m["macro_f1"] == pytest.approx((2 / 3 + 2 / 3 + 1) / 3)
    assert m["classes_averaged"] == 3  # classes absent from truth and predictions are left out


def test_class_only_predicted_counts_with_f1_zero():
    m = action_metrics([MOVE, MOVE], [MOVE, PICK])
    assert set(m["per_class"]) == {"MoveAhead_25", "PickupObject"}
    assert m["per_class"]["PickupObject"]["f1"] == 0.0
    assert m["macro_f1"] == pytest.approx((2 / 3 + 0) / 2)


def test_pad_and_unknown_ids_are_refused():
    with pytest.raises(ValueError, match="pad"):
        action_metrics([MOVE, 13], [MOVE, MOVE])
    with pytest.raises(ValueError, match="differ in length"):
        confusion_matrix([MOVE], [MOVE, MOVE])
    with pytest.raises(ValueError, match="no steps"):
        action_metrics([], [])


def test_confusion_matrix_png(tmp_path):
    cm = confusion_matrix([MOVE, LEFT, STOP], [MOVE, MOVE, STOP])
    assert cm.shape == (13, 13) and cm[LEFT, MOVE] == 1 and cm.sum() == 3
    path = save_confusion_matrix(cm, tmp_path / "cm.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_bigram_baseline_predicts_most_frequent_follower():
    train = [
        ["MoveAhead_25", "MoveAhead_25", "RotateLeft_90", "<<stop>>"],
        ["MoveAhead_25", "MoveAhead_25", "MoveAhead_25", "<<stop>>"],
    ]
    b = HistoryBaseline(1).fit(train)
    assert b.name == "previous_action"
    # after start: Move (2 of 2); after Move: Move 3, Left 1, stop 1 -> Move; after Left: stop
    assert b.predict_next([]) == MOVE
    assert b.predict_next([MOVE]) == MOVE
    assert b.predict_next([MOVE, LEFT]) == STOP
    # unseen previous action (PickupObject) backs off to the overall most frequent action (MoveAhead)
    assert b.predict_next([PICK]) == MOVE
    assert b.predict(["MoveAhead", "RotateLeft", "<<stop>>"]) == [MOVE, MOVE, STOP]  # api names accepted


def test_kgram_backs_off_to_shorter_histories():
    train = [[LEFT, MOVE, PICK, STOP], [RIGHT, MOVE, STOP]]
    b3 = HistoryBaseline(3).fit(train)
    assert b3.name == "last_3_actions"
    assert b3.predict_next([LEFT, MOVE]) == PICK  # full history seen
    assert b3.predict_next([RIGHT, MOVE]) == STOP
    # history (start, PICK, MOVE) never seen; (PICK, MOVE) never; (MOVE,) seen -> PICK/STOP tie -> smaller id
    assert b3.predict_next([PICK, MOVE]) == min(PICK, STOP)
    bigram = HistoryBaseline(1).fit(train)
    assert bigram.predict_next([LEFT, MOVE]) == min(PICK, STOP)  # bigram cannot tell the two apart


def _brute_force_kgram(train: list[list[int]], order: int) -> dict[tuple[int, ...], dict[int, int]]:
    """Counts of each (history, next action), each history cut from the START-padded whole prefix."""
    counts: dict[tuple[int, ...], dict[int, int]] = {}
    for seq in train:
        for t, a in enumerate(seq):
            padded = [START] * order + seq[:t]
            for length in range(order + 1):
                history = tuple(padded[len(padded) - length :]) if length else ()
                counts.setdefault(history, {}).setdefault(a, 0)
                counts[history][a] += 1
    return counts


def _brute_force_predict(counts: dict, order: int, history: list[int]) -> int:
    padded = [START] * order + history
    for length in range(order, -1, -1):
        seen = counts.get(tuple(padded[len(padded) - length :]) if length else ())
        if seen:
            best = max(seen.values())
            return min(a for a, c in seen.items() if c == best)
    raise AssertionError


@pytest.mark.parametrize("order", [1, 2, 3, 5])
def test_kgram_counts_and_predictions_equal_a_brute_force_count(order):
    rng = np.random.default_rng(order)
    train = [rng.integers(0, 4, rng.integers(0, 30)).tolist() for _ in range(40)] + [[MOVE]]
    b = HistoryBaseline(order).fit(train)
    expected = _brute_force_kgram(train, order)
    assert {h: dict(c) for h, c in b.counts.items()} == expected
    for seq in rng.integers(0, 5, (6, 25)).tolist():  # action 4 never seen in training: back-off
        want = [_brute_force_predict(expected, order, seq[:t]) for t in range(len(seq))]
        assert b.predict(seq) == want
        assert [b.predict_next(np.asarray(seq[:t])) for t in range(len(seq))] == want


def test_baseline_names_the_episode_and_step_of_an_action_id_out_of_range():
    with pytest.raises(ValueError, match="train episode 1 step 2: action id 13 is not a real action"):
        HistoryBaseline(2).fit([[MOVE], [MOVE, LEFT, 13]])
    with pytest.raises(ValueError, match="train episode 0 step 0: action id -1 is not a real action"):
        HistoryBaseline(1).fit([[-1, MOVE]])


def test_baseline_errors():
    with pytest.raises(ValueError, match="order"):
        HistoryBaseline(0)
    with pytest.raises(ValueError, match="no actions"):
        HistoryBaseline(1).fit([[]])
    with pytest.raises(RuntimeError, match="fit"):
        HistoryBaseline(1).predict_next([])
    with pytest.raises(ValueError, match="unknown action"):
        HistoryBaseline(1).fit([["Teleport"]])


def test_results_json_and_table(tmp_path):
    m = action_metrics([MOVE, LEFT, STOP], [MOVE, LEFT, MOVE])
    m["baselines"] = {"previous_action": {"accuracy": 0.5, "macro_f1": 0.25}}
    results = {"valid_seen": m, "valid_unseen": dict(m)}
    json_path, md_path = write_results(results, tmp_path)
    back = json.loads(json_path.read_text())
    assert set(back["valid_seen"]) >= {"accuracy", "macro_f1", "per_class", "baselines"}
    table = md_path.read_text()
    assert "| LIAM | 66.67 |" in table and "| previous_action | 50.00 | 25.00 |" in table
    assert "valid_unseen acc" in table and "macro-F1" in table
    assert "| valid_seen | 12.50 | - |" in results_table(
        {"valid_seen": {"matching": {"i2a_accuracy": 0.125}}}
    )


def test_changes_of_action_are_each_episodes_first_step_and_every_new_action():
    episodes = [[MOVE, MOVE, LEFT, LEFT, STOP], [PICK], [MOVE, MOVE]]
    assert change_steps(episodes).tolist() == [True, False, True, False, True, True, True, False]
    assert change_steps([[], [MOVE]]).tolist() == [True]
    truth = [a for e in episodes for a in e]
    repeat = [MOVE, MOVE, MOVE, LEFT, LEFT, MOVE, MOVE, MOVE]  # the previous action, MOVE at a start
    m = change_accuracies(truth, repeat, change_steps(episodes))
    # right on every continuation; at the changes, only where an episode starts with MOVE (2 of 5)
    assert m == {"change_accuracy": 2 / 5, "continuation_accuracy": 1.0, "change_steps": 5,
                 "continuation_steps": 3}  # fmt: skip
    assert change_accuracies([MOVE], [LEFT], [True])["continuation_accuracy"] is None
    with pytest.raises(ValueError, match="differ in length: 2, 2, 1"):
        change_accuracies([MOVE, MOVE], [MOVE, MOVE], [True])


def test_baselines_report_accuracy_at_changes_and_continuations():
    train = [["MoveAhead_25", "MoveAhead_25", "MoveAhead_25", "<<stop>>"]] * 3
    test = [["MoveAhead_25", "MoveAhead_25", "RotateLeft_90", "MoveAhead_25", "<<stop>>"]]
    m = baseline_metrics([HistoryBaseline(1).fit(train)], test)["previous_action"]
    # the bigram always says MoveAhead (after RotateLeft, unseen in train, by backing off): wrong at the turn
    # and the stop, the changes at steps 2 and 4; right at the changes at steps 0 and 3 and the continuation
    assert m["accuracy"] == pytest.approx(3 / 5)
    assert (m["change_steps"], m["continuation_steps"]) == (4, 1)
    assert m["change_accuracy"] == pytest.approx(2 / 4) and m["continuation_accuracy"] == 1.0
    m3 = baseline_metrics([HistoryBaseline(1).fit(train)], test, max_frames=2)["previous_action"]
    assert (m3["change_steps"], m3["continuation_steps"], m3["accuracy"]) == (1, 1, 1.0)


def test_results_table_adds_changes_and_continuations_when_reported():
    m = action_metrics([MOVE, LEFT, STOP], [MOVE, LEFT, MOVE])
    m.update(change_accuracies([MOVE, LEFT, STOP], [MOVE, LEFT, MOVE], [True, True, True]))
    m["baselines"] = {"previous_action": {"accuracy": 0.5, "macro_f1": 0.25, "change_accuracy": 0.25,
                                          "continuation_accuracy": None}}  # fmt: skip
    table = results_table({"valid_seen": m})
    assert "| predictor | valid_seen changes | valid_seen continuations |" in table
    assert "| LIAM | 66.67 | - |" in table and "| previous_action | 25.00 | - |" in table
    del m["change_accuracy"]
    assert "changes" not in results_table({"valid_seen": m})


def test_metrics_match_numpy_reference():
    rng = np.random.default_rng(0)
    t = rng.integers(0, 13, 500)
    p = np.where(rng.random(500) < 0.6, t, rng.integers(0, 13, 500))
    m = action_metrics(t, p)
    assert m["accuracy"] == pytest.approx(float((t == p).mean()))
    f1s = []
    for c in range(13):
        tp = np.sum((t == c) & (p == c))
        prec = tp / max(np.sum(p == c), 1)
        rec = tp / max(np.sum(t == c), 1)
        if np.sum(t == c) or np.sum(p == c):
            f1s.append(0 if prec + rec == 0 else 2 * prec * rec / (prec + rec))
    assert m["macro_f1"] == pytest.approx(float(np.mean(f1s)))
