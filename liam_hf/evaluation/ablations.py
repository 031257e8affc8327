"""What language and vision each contribute: the same model, teacher-forced, with one input taken away.

* instructions of another episode: every row's goal and step instructions are those of the next row of the
  split (a cyclic shift, so no row keeps its own and the instructions' distribution is unchanged);
* frames blanked: every frame is replaced by a black frame of the same size.

A model that reads its instruction loses accuracy in the first; one that looks at its frames, in the second.
"""

from __future__ import annotations

import io
from typing import Any

import numpy as np
from PIL import Image

from liam_hf.data.frames import decode_frame
from liam_hf.evaluation.evaluate import teacher_forced_predictions
from liam_hf.evaluation.metrics import action_metrics

SWAPPED = "instructions of another episode"
BLANKED = "frames blanked"


def swap_instructions(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Copies of the rows, row i with the goal and instructions of row i + 1 (the last with the first's)."""
    if len(rows) < 2:
        raise ValueError(f"swapping instructions needs at least 2 episodes, got {len(rows)}")
    out = []
    for i, row in enumerate(rows):
        other = rows[(i + 1) % len(rows)]
        out.append({**row, "goal": other["goal"], "instructions": list(other["instructions"])})
    return out


def blank_frames(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Copies of the rows with every frame a black PNG of the row's frame size."""
    out, blanks = [], {}
    for row in rows:
        frames = list(row.get("frames") or [])
        if frames:
            size = decode_frame(frames[0]).size
            if size not in blanks:
                buf = io.BytesIO()
                Image.new("RGB", size).save(buf, format="PNG")
                blanks[size] = buf.getvalue()
            frames = [{"bytes": blanks[size], "path": None}] * len(frames)
        out.append({**row, "frames": frames})
    return out


def ablation_metrics(model: Any, processor: Any, rows: Any, **predict_kwargs: Any) -> dict[str, dict]:
    """{SWAPPED: metrics, BLANKED: metrics} of `model` on `rows`.

    Keyword arguments as `teacher_forced_predictions`; each metrics dict as `action_metrics` (per-class parts
    left out).
    """
    rows = [rows[i] for i in range(len(rows))]
    out = {}
    for name, variant in ((SWAPPED, swap_instructions(rows)), (BLANKED, blank_frames(rows))):
        y_true, y_pred = teacher_forced_predictions(model, processor, variant, **predict_kwargs)
        metrics = action_metrics(np.asarray(y_true), np.asarray(y_pred))
        out[name] = {k: metrics[k] for k in ("accuracy", "macro_f1", "num_steps")}
    return out
