"""The demo's two ablations: instructions of another episode, frames blanked."""

from __future__ import annotations

import io

import numpy as np
import pytest
from PIL import Image

from liam_hf.evaluation.ablations import BLANKED, SWAPPED, blank_frames, swap_instructions
from liam_hf.evaluation.report import results_table


def _png(color: int, size: tuple[int, int] = (6, 4)) -> dict:
    buf = io.BytesIO()
    Image.new("RGB", size, (color, color, color)).save(buf, format="PNG")
    return {"bytes": buf.getvalue(), "path": None}


def _rows(n: int) -> list[dict]:
    return [
        {
            "goal": f"goal {i}",
            "instructions": [f"step {i}"],
            "actions": ["MoveAhead"],
            "frames": [_png(200)] * 2,
        }
        for i in range(n)
    ]


def test_every_row_gets_another_rows_instructions_and_keeps_the_rest() -> None:
    rows = _rows(3)
    swapped = swap_instructions(rows)
    assert [r["goal"] for r in swapped] == ["goal 1", "goal 2", "goal 0"]
    assert [r["instructions"] for r in swapped] == [["step 1"], ["step 2"], ["step 0"]]
    pairs = zip(swapped, rows, strict=True)
    assert all(s["actions"] == r["actions"] and s["frames"] == r["frames"] for s, r in pairs)
    assert rows[0]["goal"] == "goal 0"  # the input is not changed
    with pytest.raises(ValueError, match="at least 2 episodes, got 1"):
        swap_instructions(rows[:1])


def test_blanked_frames_are_black_of_the_same_size_and_count() -> None:
    rows = _rows(2)
    blanked = blank_frames(rows)
    for b, r in zip(blanked, rows, strict=True):
        assert len(b["frames"]) == len(r["frames"]) and b["goal"] == r["goal"]
        image = Image.open(io.BytesIO(b["frames"][0]["bytes"]))
        assert image.size == (6, 4) and not np.asarray(image).any()
    assert Image.open(io.BytesIO(rows[0]["frames"][0]["bytes"])).getpixel((0, 0)) == (200, 200, 200)


def test_results_table_shows_the_ablation_rows_under_the_model() -> None:
    split = {
        "accuracy": 0.8,
        "macro_f1": 0.6,
        "ablations": {
            SWAPPED: {"accuracy": 0.7, "macro_f1": 0.5},
            BLANKED: {"accuracy": 0.6, "macro_f1": 0.4},
        },
        "baselines": {"previous_action": {"accuracy": 0.5, "macro_f1": 0.2}},
    }
    lines = [line for line in results_table({"valid_seen": split}).splitlines() if line.startswith("| ")]
    assert lines[1:] == [
        "| LIAM | 80.00 | 60.00 |",
        f"| LIAM, {SWAPPED} | 70.00 | 50.00 |",
        f"| LIAM, {BLANKED} | 60.00 | 40.00 |",
        "| previous_action | 50.00 | 20.00 |",
    ]
