"""The one reading of a row's fields: its instruction, and its frames whatever form a frame arrives in."""

from __future__ import annotations

import io

import numpy as np
import pytest
from PIL import Image

from liam_hf.data.frames import decode_frame
from liam_hf.data.instructions import instruction_of


def _pixels() -> np.ndarray:
    return np.random.default_rng(0).integers(0, 256, (6, 5, 3), dtype=np.uint8)


def test_every_form_of_a_frame_decodes_to_the_same_rgb_image(tmp_path):
    pixels = _pixels()
    png = io.BytesIO()
    Image.fromarray(pixels).save(png, format="PNG")
    path = tmp_path / "frame.png"
    path.write_bytes(png.getvalue())
    forms = [
        Image.fromarray(pixels),
        Image.fromarray(pixels).convert("RGBA"),  # converted, as a frame with alpha from a PNG would be
        pixels,
        {"bytes": png.getvalue(), "path": None},  # an undecoded datasets.Image value
        {"bytes": None, "path": str(path)},
        str(path),
        path,
    ]
    for form in forms:
        image = decode_frame(form)
        assert image.mode == "RGB" and np.array_equal(np.asarray(image), pixels), type(form)


@pytest.mark.parametrize("frame", [3, None, {"bytes": None, "path": None}, [1, 2, 3]])
def test_a_frame_that_is_not_an_image_is_refused_naming_its_type(frame):
    with pytest.raises(ValueError, match=f"cannot read a frame from {type(frame).__name__}"):
        decode_frame(frame)


def test_instruction_is_the_goal_then_the_steps_of_a_row_or_an_observation():
    row = {"goal": "Put a mug away.", "instructions": ["Go to the sink.", "Pick up the mug."], "frames": []}
    assert instruction_of(row) == ["Put a mug away.", "Go to the sink.", "Pick up the mug."]
    observation = {"rgb": _pixels(), "goal": "Heat an egg.", "instructions": ("Open the microwave.",)}
    assert instruction_of(observation) == ["Heat an egg.", "Open the microwave."]
