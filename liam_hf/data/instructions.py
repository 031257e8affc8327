"""How a row's instruction is read: the goal sentence, then the step sentences.

The one home of this reading, shared by the collators, the feature and text caches, evaluation and the
closed-loop policies (an environment observation carries the instruction under the same keys as a row).
A row's frames are read by ``liam_hf.data.frames``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any


def instruction_of(row: Mapping[str, Any]) -> list[str]:
    """The goal sentence first, then the step instructions (docs/design.md 1.1), of a row or observation."""
    return [row["goal"], *row["instructions"]]
