"""Frames and semantic maps as compact bytes for the pages, and maps drawn as images for the GIFs.

- Frames: JPEG at a modest size, as ``data:`` URIs (one self-contained file).
- Maps: quantised to uint8, differenced along time (maps are cumulative, so most cells do not change from
  one step to the next), then zero runs coded as varints (`encode_maps`); the page decodes them in a few
  lines of JavaScript and draws them itself, so any mix of channels can be shown.
- `render_map` draws the same picture as the page (colours of `channel_colors`, agent pose and heading)
  with PIL, for the GIFs.
"""

from __future__ import annotations

import base64
import io
import itertools
import math
from collections.abc import Sequence

import numpy as np
from PIL import Image, ImageDraw

#: Colours of the base channels (obstacles, explored, current location, past locations).
BASE_COLORS: tuple[tuple[int, int, int], ...] = ((70, 70, 80), (176, 208, 240), (220, 30, 40), (250, 170, 70))
#: Colours cycled over the object-class channels.
OBJECT_COLORS: tuple[tuple[int, int, int], ...] = (
    (40, 160, 70), (150, 60, 190), (20, 150, 160), (200, 60, 140), (120, 120, 20), (30, 90, 200),
)  # fmt: skip
#: The order channels are painted in (later ones on top): explored, past, obstacles, objects, current.
BASE_PAINT_ORDER: tuple[int, ...] = (1, 3, 0)
CURRENT_CHANNEL = 2
AGENT_COLOR = (10, 10, 10)
#: The agent's arrow in pixels: tip ahead of the pose, back behind it, half its width.
AGENT_SIZE = (9.0, 5.0, 6.0)
NO_FRAME_COLOR = (222, 222, 226)


def channel_colors(num_channels: int) -> list[tuple[int, int, int]]:
    """One RGB colour per map channel."""
    objects = [OBJECT_COLORS[i % len(OBJECT_COLORS)] for i in range(num_channels - len(BASE_COLORS))]
    return [*BASE_COLORS, *objects][:num_channels]


def paint_order(num_channels: int) -> list[int]:
    """Channel indices in painting order (the current location last, on top)."""
    return [*BASE_PAINT_ORDER, *range(len(BASE_COLORS), num_channels), CURRENT_CHANNEL]


def fit_frame(frame: Image.Image, size: int) -> Image.Image:
    """The frame scaled down (never up) so that its longer side is at most `size` pixels."""
    frame = frame.convert("RGB")
    scale = size / max(frame.size)
    if scale < 1:
        frame = frame.resize(
            (max(1, round(frame.width * scale)), max(1, round(frame.height * scale))), Image.LANCZOS
        )
    return frame


def frame_data_uri(frame: Image.Image, size: int = 300, quality: int = 75) -> str:
    """A JPEG ``data:`` URI of a frame scaled to at most `size` pixels."""
    buf = io.BytesIO()
    fit_frame(frame, size).save(buf, format="JPEG", quality=quality, optimize=True)
    return "data:image/jpeg;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def quantize_maps(maps: np.ndarray) -> np.ndarray:
    """Float maps in [0, 1] -> uint8 (value * 255, rounded), same shape."""
    return np.rint(np.clip(np.asarray(maps, dtype=np.float32), 0.0, 1.0) * 255.0).astype(np.uint8)


def _varint(value: int, out: bytearray) -> None:
    while value >= 0x80:
        out.append((value & 0x7F) | 0x80)
        value >>= 7
    out.append(value)


def encode_zero_runs(data: np.ndarray) -> bytes:
    """uint8 bytes -> (varint zero-run, varint literal-count, literal bytes)* ; see `decode_zero_runs`."""
    data = np.asarray(data, dtype=np.uint8).ravel()
    out = bytearray()
    if not len(data):
        return bytes(out)
    nonzero = data != 0
    bounds = [0, *(np.flatnonzero(np.diff(nonzero.astype(np.int8))) + 1).tolist(), len(data)]
    runs = list(itertools.pairwise(bounds))
    if nonzero[0]:
        runs.insert(0, (0, 0))  # streams start with a zero run
    for k in range(0, len(runs), 2):
        zs, ze = runs[k]
        _varint(ze - zs, out)
        ls, le = runs[k + 1] if k + 1 < len(runs) else (ze, ze)
        _varint(le - ls, out)
        out += data[ls:le].tobytes()
    return bytes(out)


def decode_zero_runs(code: bytes, size: int) -> np.ndarray:
    """Inverse of `encode_zero_runs` (the page's JavaScript decoder does the same)."""
    out = np.zeros(size, dtype=np.uint8)
    i = o = 0

    def varint() -> int:
        nonlocal i
        value = shift = 0
        while True:
            b = code[i]
            i += 1
            value |= (b & 0x7F) << shift
            shift += 7
            if b < 0x80:
                return value

    while i < len(code):
        o += varint()
        n = varint()
        out[o : o + n] = np.frombuffer(code[i : i + n], dtype=np.uint8)
        i += n
        o += n
    return out


def encode_maps(maps: np.ndarray) -> str:
    """(T, C, R, R) maps -> base64 of the zero-run code of their uint8 differences along T."""
    q = quantize_maps(maps)
    delta = q.copy()
    delta[1:] = (q[1:].astype(np.int16) - q[:-1].astype(np.int16)) % 256
    return base64.b64encode(encode_zero_runs(delta)).decode("ascii")


def decode_maps(text: str, shape: Sequence[int]) -> np.ndarray:
    """Inverse of `encode_maps`: the uint8 maps of `shape` (T, C, R, R)."""
    flat = decode_zero_runs(base64.b64decode(text), int(np.prod(shape))).reshape(shape)
    return np.cumsum(flat, axis=0, dtype=np.uint64).astype(np.uint8)  # sums mod 256


def composite_map(maps_t: np.ndarray, channels: Sequence[int] | None = None) -> np.ndarray:
    """(C, R, R) maps of one step -> (R, R, 3) uint8 RGB: each selected channel blended by its value."""
    num = maps_t.shape[0]
    selected = set(range(num) if channels is None else channels)
    img = np.full((*maps_t.shape[1:], 3), 255.0)
    colors = channel_colors(num)
    for c in paint_order(num):
        if c in selected:
            alpha = np.clip(maps_t[c], 0, 1)[..., None]
            img = img * (1 - alpha) + np.asarray(colors[c], dtype=np.float64) * alpha
    return np.rint(img).astype(np.uint8)


def map_window(maps: np.ndarray, poses: np.ndarray, margin: int = 2) -> tuple[int, int, int]:
    """(top row, left column, side) of the square of cells that holds everything an episode's maps show.

    maps (T, C, R, R); poses (T, >= 2) rows and columns. Pages and animations zoom to it: a room takes a
    small part of the 12 m map.
    """
    size = maps.shape[-1]
    used = np.argwhere(maps.max(axis=(0, 1)) > 0)
    pts = (
        np.concatenate([used, np.floor(poses[:, :2]).astype(np.int64)])
        if len(used)
        else np.floor(poses[:, :2])
    )
    lo, hi = pts.min(axis=0) - margin, pts.max(axis=0) + margin + 1
    side = int(min(size, max(hi - lo)))
    top, left = (int(np.clip(lo[k] - (side - (hi[k] - lo[k])) // 2, 0, size - side)) for k in range(2))
    return top, left, side


def agent_triangle(row: float, col: float, heading: float, scale: float) -> list[tuple[float, float]]:
    """Pixel corners (x, y) of the agent's arrow (x along columns, y along rows, `scale` pixels per cell)."""
    h = math.radians(heading)
    fx, fy = math.cos(h), math.sin(h)
    cx, cy = col * scale, row * scale
    tip, back, half = AGENT_SIZE
    return [
        (cx + fx * tip, cy + fy * tip),
        (cx - fx * back - fy * half, cy - fy * back + fx * half),
        (cx - fx * back + fy * half, cy - fy * back - fx * half),
    ]


def render_map(
    maps_t: np.ndarray,
    pose: Sequence[float],
    window: tuple[int, int, int] | None = None,
    channels: Sequence[int] | None = None,
    size: int = 240,
) -> Image.Image:
    """One step's map (C, R, R) cropped to `window` as a `size`-pixel RGB square with the agent's arrow."""
    top, left, side = window or (0, 0, maps_t.shape[-1])
    rgb = composite_map(maps_t[:, top : top + side, left : left + side], channels)
    img = Image.fromarray(rgb).resize((size, size), Image.NEAREST)
    triangle = agent_triangle(pose[0] - top, pose[1] - left, pose[2], size / side)
    ImageDraw.Draw(img).polygon(triangle, fill=AGENT_COLOR)
    return img


def no_frame_image(size: int) -> Image.Image:
    """The panel shown where an episode has no pixels."""
    img = Image.new("RGB", (size, size), NO_FRAME_COLOR)
    draw = ImageDraw.Draw(img)
    text = "no frame"
    x0, y0, x1, y1 = draw.textbbox((0, 0), text)
    draw.text(((size - (x1 - x0)) / 2, (size - (y1 - y0)) / 2), text, fill=(90, 90, 100))
    return img
