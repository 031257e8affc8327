"""The action labels of dataset rows: ``load_alfred`` stores each action as a ``ClassLabel`` id of a name.

The names are the real actions of the vocabulary (stop last; pad never occurs in data) in the vocabulary's
order, so a row's ids are the default model's action ids. Code that reads a row's actions takes either form.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from liam_hf.processing.processing_liam import ACTIONS, NUM_REAL_ACTIONS

#: The ``ClassLabel`` names of the ``actions`` column, id = position.
ACTION_NAMES: tuple[str, ...] = ACTIONS[:NUM_REAL_ACTIONS]


def action_names(actions: Sequence[int | str], where: str = "actions") -> list[str]:
    """Return the names of a row's actions, given as ``ClassLabel`` ids (``load_alfred`` rows) or as names."""
    out = []
    for a in actions:
        if isinstance(a, str):
            out.append(a)
        elif isinstance(a, (int, np.integer)) and not isinstance(a, bool) and 0 <= a < len(ACTION_NAMES):
            out.append(ACTION_NAMES[int(a)])
        else:
            raise ValueError(
                f"{where}: {a!r} is neither an action name nor a label id 0 .. {len(ACTION_NAMES) - 1}"
            )
    return out
