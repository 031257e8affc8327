"""The rules every ALFRED value is checked against.

Defined once for the raw reader, the Parquet shards and the maps: finite numbers in range, file names that
stay inside their folder, decodable images.

A rule that fails raises ``AlfredFormatError`` naming the file, the field and what was expected.
"""

from __future__ import annotations

import io
import math
import os
from pathlib import Path

from liam_hf.data.errors import DataError

#: Largest |x| or |z| of a position, metres. AI2-THOR rooms span under 20 m (the real data's largest
#: |x|, |z| over every start pose and object is 14.7 m); anything far beyond is not a place in a scene.
POSITION_LIMIT_M = 100.0
#: Largest |rotation| (degrees about the vertical axis; ALFRED uses 0, 90, 180, 270).
ROTATION_LIMIT_DEG = 360.0
#: Largest |horizon| (camera pitch in degrees, > 0 looks down; ALFRED starts at 30).
HORIZON_LIMIT_DEG = 90.0
#: Limits of the start pose's fields.
POSE_LIMITS: dict[str, float] = {
    "x": POSITION_LIMIT_M,
    "z": POSITION_LIMIT_M,
    "rotation": ROTATION_LIMIT_DEG,
    "horizon": HORIZON_LIMIT_DEG,
}
#: Largest subgoal index (the rows store it as int32).
HIGH_IDX_LIMIT = 2**31 - 1


class AlfredFormatError(DataError):
    """A trial file (or shard, or row) that does not follow the ALFRED format.

    Names the file, the field and what was expected. A ``DataError`` (so a ``ValueError``): the ``liam``
    commands report it in one line.
    """

    def __init__(self, file: str | os.PathLike, field: str, problem: str) -> None:
        self.file = str(file)
        self.field = field
        self.problem = problem
        super().__init__(f"{self.file}: field {field!r}: {problem}")


def checked_number(value: object, limit: float, file: str | os.PathLike, field: str) -> float:
    """``value`` as a float if it is a JSON number (not a bool), finite and within ``[-limit, limit]``."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise AlfredFormatError(file, field, f"expected a number, got {type(value).__name__}")
    try:
        number = float(value)
    except OverflowError:
        raise AlfredFormatError(
            file,
            field,
            f"a {len(str(abs(value)))}-digit number is out of range; expected |value| <= {limit:g}",
        ) from None
    problem = number_problem(number, limit)
    if problem:
        raise AlfredFormatError(file, field, problem)
    return number


def number_problem(number: float, limit: float) -> str | None:
    """What is wrong with a number that must be finite and within ``[-limit, limit]`` (None if nothing)."""
    if not math.isfinite(number):
        return f"expected a finite number, got {number}"
    if abs(number) > limit:
        return f"{number:g} is out of range; expected |value| <= {limit:g}"
    return None


def checked_index(value: object, previous: int, file: str | os.PathLike, field: str) -> int:
    """A subgoal index: an int (not a bool) in ``[previous, HIGH_IDX_LIMIT]`` (indices never go back)."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise AlfredFormatError(file, field, f"expected an int subgoal index, got {type(value).__name__}")
    if not 0 <= value <= HIGH_IDX_LIMIT:
        shown = value if abs(value) < 10**12 else f"a {len(str(abs(value)))}-digit number"
        raise AlfredFormatError(
            file, field, f"{shown} is out of range; expected 0 <= high_idx <= {HIGH_IDX_LIMIT}"
        )
    if value < previous:
        raise AlfredFormatError(
            file, field, f"high_idx {value} goes back from {previous}; subgoal indices never decrease"
        )
    return value


def plain_file_name(name: str, folder: Path, file: str | os.PathLike, field: str) -> str:
    """``name`` if it names an entry of ``folder`` itself: no separator, no ``..``, not absolute."""
    if not name or name in (".", "..") or "/" in name or "\\" in name or "\0" in name or os.path.isabs(name):
        raise AlfredFormatError(
            file, field, f"{name!r} is not a file name inside {folder}; names must stay inside their folder"
        )
    return name


def inside(path: Path, folder: Path, file: str | os.PathLike, field: str) -> Path:
    """``path`` if it resolves (through symlinks) inside ``folder``; otherwise an error naming the target."""
    real = path.resolve()
    if not real.is_relative_to(folder.resolve()):
        raise AlfredFormatError(
            file,
            field,
            f"{path} resolves to {real}, which is not inside {folder}; files must stay inside their folder",
        )
    return path


def check_image(
    data: bytes, path: str | os.PathLike, file: str | os.PathLike, field: str, *, decode: bool
) -> None:
    """Raise unless ``data`` is an image PIL can read: ``verify`` always, a full decode when ``decode``."""
    from PIL import Image

    try:
        with Image.open(io.BytesIO(data)) as image:
            image.verify()
        if decode:
            with Image.open(io.BytesIO(data)) as image:
                image.load()
    except Exception as exc:  # noqa: BLE001  (PIL raises UnidentifiedImageError, SyntaxError, OSError, ...)
        raise AlfredFormatError(
            file, field, f"frame file {path} is not a decodable image ({type(exc).__name__}: {exc})"
        ) from None
