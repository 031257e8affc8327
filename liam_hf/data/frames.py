"""Dataset frames to CLIP pixel values, each frame decoded and preprocessed once per process.

Training and evaluation read the same frames many times (image-action pairs, triple episodes, the feature
cache, evaluation and its ablations), and decoding a PNG and resizing it costs more than a small CLIP's
forward pass. The preprocessing is per frame (resize, crop, normalise), so a frame's pixel values served
from memory are the values ``processor.preprocess_images`` computes for it. The cache keeps each frame as
``processor.resize_images`` makes it (uint8, a quarter of the bytes of its float pixel values) and
normalises on the way out. Frames are keyed by their content (a hash of the PNG / JPEG bytes, or the file's
path, size and modification time) and by the processor's image transform; the cache stops growing at
``MAX_CACHE_BYTES``.
"""

from __future__ import annotations

import hashlib
import io
import os
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np
import torch
from PIL import Image

#: Upper bound of the cached frames of one process (bytes); frames beyond it are preprocessed anew. The
#: demo's 720 trials at 64 px (27,621 frames, 12 KiB each in uint8) take 324 MiB; at 224 px about 7,100
#: frames fit (a quarter of that as float pixel values, which other transforms keep).
MAX_CACHE_BYTES = 1 << 30


def decode_frame(frame: Any) -> Image.Image:
    """A frame from a dataset row (decoded PIL image, or {"bytes", "path"} when undecoded) as RGB PIL."""
    if isinstance(frame, Image.Image):
        return frame.convert("RGB")
    if isinstance(frame, dict):
        if frame.get("bytes"):
            return Image.open(io.BytesIO(frame["bytes"])).convert("RGB")
        if frame.get("path"):
            return Image.open(frame["path"]).convert("RGB")
    if isinstance(frame, (str, os.PathLike)):
        with Image.open(frame) as im:
            return im.convert("RGB")
    if isinstance(frame, np.ndarray):
        return Image.fromarray(frame).convert("RGB")
    raise ValueError(f"cannot read a frame from {type(frame).__name__}")


def frame_key(frame: Any) -> bytes | tuple | None:
    """What identifies a frame's content: the hash of its bytes, or (path, size, mtime) of its file.

    None for frames already in memory (PIL images, arrays), which are not cached.
    """
    path = None
    if isinstance(frame, dict):
        if frame.get("bytes"):
            return hashlib.blake2b(frame["bytes"], digest_size=16).digest()
        path = frame.get("path")
    elif isinstance(frame, (str, os.PathLike)):
        path = frame
    if not path:
        return None
    st = os.stat(path)
    return (os.path.abspath(path), st.st_size, st.st_mtime_ns)


class PixelCache:
    """Resized frames (3, S, S) per (image transform, frame content), up to ``max_bytes``.

    uint8 as ``processor.resize_images`` makes them; float pixel values for transforms without that stage.
    """

    def __init__(self, max_bytes: int = MAX_CACHE_BYTES) -> None:
        self.max_bytes = max_bytes
        self.nbytes = 0
        self.items: dict[tuple[str, Any], torch.Tensor] = {}

    def clear(self) -> None:
        """Forget every cached frame."""
        self.items.clear()
        self.nbytes = 0

    def pixels(self, processor: Any, frames: Sequence[Any]) -> torch.Tensor:
        """``processor.preprocess_images`` of the decoded frames, (N, 3, S, S) float32."""
        transform = f"{type(processor).__name__}:{processor.image_transform!r}"
        keys = [frame_key(f) for f in frames]
        out: list[torch.Tensor | None] = [None if k is None else self.items.get((transform, k)) for k in keys]
        missing = [i for i, x in enumerate(out) if x is None]
        if len(missing) == len(frames):  # nothing cached (or no frames): one batch, nothing to stack
            fresh = decode_and_resize(processor, frames)
            self._store(transform, keys, range(len(frames)), fresh)
            return _finish(processor, fresh)
        if missing:
            fresh = decode_and_resize(processor, [frames[i] for i in missing])
            self._store(transform, keys, missing, fresh)
            for i, px in zip(missing, fresh, strict=True):
                out[i] = px
        return _finish(processor, torch.stack(out))  # type: ignore[arg-type]

    def _store(self, transform: str, keys: list, which: Sequence[int], resized: torch.Tensor) -> None:
        for i, px in zip(which, resized, strict=True):
            if keys[i] is not None and self.nbytes + px.nbytes <= self.max_bytes:
                self.items[(transform, keys[i])] = px.clone()
                self.nbytes += px.nbytes


def _resize(processor: Any, images: list[Image.Image]) -> torch.Tensor:
    """What the cache keeps of decoded frames: ``resize_images``'s uint8 (or float pixel values).

    Float pixel values only for a transform without a uint8 stage.
    """
    resized = processor.resize_images(images)
    if resized is not None:
        return resized
    pixels = processor.preprocess_images(images)
    return pixels if isinstance(pixels, torch.Tensor) else torch.as_tensor(np.asarray(pixels))


def _finish(processor: Any, resized: torch.Tensor) -> torch.Tensor:
    """``_resize``'s output as pixel values (float32, normalised)."""
    return processor.normalize_images(resized) if resized.dtype == torch.uint8 else resized


#: Frames per thread below which decoding stays on the calling thread (the agent's one frame per step).
MIN_FRAMES_PER_THREAD = 4


def decode_and_preprocess(processor: Any, frames: Sequence[Any]) -> torch.Tensor:
    """``processor.preprocess_images`` of the decoded frames, (N, 3, S, S), decoded on every core."""
    return _finish(processor, decode_and_resize(processor, frames))


def decode_and_resize(processor: Any, frames: Sequence[Any]) -> torch.Tensor:
    """``_resize`` of the decoded frames (uint8 where the transform allows), in chunks on every core.

    PNG / JPEG decoding and PIL resizing release the GIL, so chunks run in parallel threads. The
    preprocessing is per frame, so the values equal one call on the whole list.

    The threads live for one call. A thread that has run a torch op keeps an OpenMP team of its own, and
    while such idle teams exist libgomp counts more threads than cores and stops the training loop's
    OpenMP workers from spinning between parallel regions: a kept pool made the demo model's later training
    steps about 1.2x slower (benchmarks/decode_threads.py), its end-to-end loop 1.3x.
    """
    workers = min(os.cpu_count() or 1, len(frames) // MIN_FRAMES_PER_THREAD)
    if workers < 2:
        return _resize(processor, [decode_frame(f) for f in frames])
    size = -(-len(frames) // workers)
    chunks = [frames[i : i + size] for i in range(0, len(frames), size)]
    with ThreadPoolExecutor(max_workers=len(chunks), thread_name_prefix="liam-decode") as pool:
        parts = list(pool.map(lambda chunk: _resize(processor, [decode_frame(f) for f in chunk]), chunks))
    return torch.cat(parts)


#: The process's cache (training stages, the feature cache and evaluation share it).
PIXELS = PixelCache()


def pixel_values(processor: Any, frames: Sequence[Any]) -> torch.Tensor:
    """Pixel values (N, 3, S, S) of dataset frames as ``processor.preprocess_images`` makes them.

    Served from the process's cache where the frame was seen before.
    """
    return PIXELS.pixels(processor, frames)


def padded_pixel_values(processor: Any, episodes: Sequence[Sequence[Any]]) -> torch.Tensor:
    """(B, T, 3, S, S) pixel values of episodes' frames, zero-padded to the longest, as the processor pads."""
    per_episode = [pixel_values(processor, frames) for frames in episodes]
    steps = max((len(p) for p in per_episode), default=0)
    shape = per_episode[0].shape[1:] if per_episode else (3, 0, 0)
    out = torch.zeros((len(per_episode), steps, *shape), dtype=torch.float32)
    for i, p in enumerate(per_episode):
        out[i, : len(p)] = p
    return out
