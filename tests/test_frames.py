"""The frame cache (liam_hf/data/frames.py): pixel values served from memory equal the processor's.

For single frames, image-action pairs and whole episodes; the cache stops at its size bound.
"""

from __future__ import annotations

import io
import threading

import numpy as np
import pytest
import torch
from PIL import Image
from training_utils import synthetic_root, tiny_train_config

from liam_hf.data import frames as frames_module
from liam_hf.data.collators import EpisodeCollator, PairCollator, decode_frame
from liam_hf.data.frames import PIXELS, PixelCache, decode_and_preprocess, frame_key
from liam_hf.data.rows import load_rows
from liam_hf.training.trainer import build_model, rows_by_index


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = synthetic_root(tmp_path_factory)
    cfg = tiny_train_config(root, tmp_path_factory.mktemp("run"))
    _, processor = build_model(cfg)
    return processor, load_rows(str(root), "train", max_episodes=3)


def _png(color: tuple[int, int, int]) -> dict:
    buf = io.BytesIO()
    Image.new("RGB", (40, 30), color).save(buf, format="PNG")
    return {"bytes": buf.getvalue(), "path": None}


def test_cached_pixels_equal_the_processors(data) -> None:
    processor, rows = data
    frames = list(rows[0]["frames"][:5])
    expected = processor.preprocess_images([decode_frame(f) for f in frames])
    cache = PixelCache()
    first = cache.pixels(processor, frames)
    assert len(cache.items) == 5
    again = cache.pixels(processor, frames[2:] + frames[:2])  # all from memory, in the order asked
    assert torch.equal(first, expected)
    assert torch.equal(again, torch.cat([expected[2:], expected[:2]]))
    mixed = cache.pixels(processor, [frames[0], _png((1, 2, 3)), np.zeros((30, 40, 3), np.uint8)])
    assert torch.equal(mixed[0], expected[0]) and len(cache.items) == 6  # arrays are not cached
    assert torch.equal(mixed[2], processor.preprocess_images([Image.new("RGB", (40, 30))])[0])


def test_the_cache_keeps_frames_as_uint8_and_serves_the_processors_values(data) -> None:
    """A quarter of the bytes of float pixel values, so the demo's 27,621 frames fit in the cache."""
    processor, rows = data
    frames = list(rows[0]["frames"][:4])
    cache = PixelCache()
    served = cache.pixels(processor, frames)
    kept = list(cache.items.values())
    assert all(px.dtype == torch.uint8 and px.shape == served.shape[1:] for px in kept)
    assert cache.nbytes == served.numel()  # one byte per value
    assert torch.equal(served, processor.preprocess_images([decode_frame(f) for f in frames]))
    assert torch.equal(processor.normalize_images(torch.stack(kept)), served)


def test_a_transform_without_a_uint8_stage_is_cached_as_pixel_values(data, monkeypatch) -> None:
    processor, rows = data
    frames = list(rows[0]["frames"][:3])
    expected = processor.preprocess_images([decode_frame(f) for f in frames])
    monkeypatch.setattr(type(processor), "resize_images", lambda self, frames, where="frames": None)
    cache = PixelCache()
    assert torch.equal(cache.pixels(processor, frames), expected)
    assert torch.equal(cache.pixels(processor, frames[::-1]), expected.flip(0))
    assert all(px.dtype == torch.float32 for px in cache.items.values())


def test_parallel_decoding_equals_one_call_in_order(data, monkeypatch) -> None:
    """Chunks decoded on several threads give the processor's values of the whole list, in its order."""
    processor, rows = data
    frames = [f for row in rows for f in row["frames"]][:23]  # not a multiple of the chunk size
    expected = processor.preprocess_images([decode_frame(f) for f in frames])
    monkeypatch.setattr(frames_module.os, "cpu_count", lambda: 3)
    threads = set()
    decode = frames_module.decode_frame

    def spy(frame):
        threads.add(threading.current_thread().name)
        return decode(frame)

    monkeypatch.setattr(frames_module, "decode_frame", spy)
    assert torch.equal(decode_and_preprocess(processor, frames), expected)
    assert len(threads) > 1 and all(name.startswith("liam-decode") for name in threads)


def test_the_decoding_threads_end_with_the_call(data, monkeypatch) -> None:
    """No decoding thread outlives its call: idle threads with OpenMP teams slow every later training step."""
    processor, rows = data
    frames = list(rows[0]["frames"][:16])
    monkeypatch.setattr(frames_module.os, "cpu_count", lambda: 2)  # decode on threads on any machine
    decode_and_preprocess(processor, frames)
    assert [t.name for t in threading.enumerate() if t.name.startswith("liam-decode")] == []


def test_a_bad_frame_in_a_parallel_chunk_raises_its_own_error(data) -> None:
    processor, rows = data
    frames = list(rows[0]["frames"][:12]) + [{"bytes": b"not a png", "path": None}]
    with pytest.raises(Exception, match="cannot identify image file"):
        decode_and_preprocess(processor, frames)


def test_a_forked_worker_decodes_with_its_own_threads(data, monkeypatch) -> None:
    """A DataLoader worker forked after the parent decoded on threads decodes on threads of its own.

    A real worker: torch's worker loop runs one torch thread, without which libgomp hangs a forked child's
    first parallel op whenever the parent ran one (any op, not only decoding).
    """
    from torch.utils.data import DataLoader

    processor, rows = data
    frames = list(rows[0]["frames"][:16])
    monkeypatch.setattr(frames_module.os, "cpu_count", lambda: 2)  # decode on threads on any machine
    expected = decode_and_preprocess(processor, frames)  # the parent has decoded on threads
    decode = frames_module.decode_frame

    def spy(frame):
        threads.add(threading.current_thread().name)
        return decode(frame)

    def collate(chunk):  # runs in the worker, with the worker's own copy of `threads`
        threads.clear()
        return decode_and_preprocess(processor, chunk), sorted(threads)

    threads: set[str] = set()
    monkeypatch.setattr(frames_module, "decode_frame", spy)
    loader = DataLoader(
        [frames],
        batch_size=None,
        num_workers=1,
        multiprocessing_context="fork",
        collate_fn=collate,
        timeout=60,
    )
    pixels, names = next(iter(loader))
    assert torch.equal(pixels, expected)
    assert len(names) == 2 and all(name.startswith("liam-decode") for name in names)


def test_same_bytes_same_key_and_the_size_bound(data) -> None:
    processor, _ = data
    assert frame_key(_png((9, 9, 9))) == frame_key(_png((9, 9, 9))) != frame_key(_png((9, 9, 8)))
    assert frame_key(np.zeros((2, 2, 3), np.uint8)) is None
    small = PixelCache(max_bytes=1)
    small.pixels(processor, [_png((5, 5, 5))])
    assert small.items == {} and small.nbytes == 0


def test_collators_with_the_cache_equal_the_processor(data) -> None:
    """Episodes and pairs from cached frames equal what the processor makes from the decoded frames."""
    processor, rows = data
    rows = [rows[i] for i in range(len(rows))]
    PIXELS.clear()
    batch = EpisodeCollator(processor, map_object_classes=(), max_frames=8)(rows)
    lengths = [min(8, len(r["actions"])) for r in rows]
    direct = processor(
        instructions=[[r["goal"], *r["instructions"]] for r in rows],
        frames=[[decode_frame(f) for f in r["frames"][:n]] for r, n in zip(rows, lengths, strict=True)],
        actions=[list(r["actions"][:n]) for r, n in zip(rows, lengths, strict=True)],
        objects=[list(r["objects"][:n]) for r, n in zip(rows, lengths, strict=True)],
        return_tensors="pt",
    )
    assert torch.equal(batch["pixel_values"], direct["pixel_values"])
    assert torch.equal(batch["action_ids"], direct["action_ids"])
    pairs = PairCollator(processor)([(rows[0], 1), (rows[1], 0)])
    want = processor.preprocess_images([decode_frame(rows[0]["frames"][t]) for t in (1, 2)])
    assert torch.equal(pairs["pixel_values"][0], want)
    short = {**rows[0], "frames": rows[0]["frames"][:3]}
    with pytest.raises(ValueError, match="episode 0: 3 frames for 8 steps"):
        EpisodeCollator(processor, map_object_classes=(), max_frames=8)([short])


def test_rows_by_index_reads_each_row_once_in_one_batch(data) -> None:
    _, rows = data
    got = rows_by_index(rows, [2, 0, 2])
    assert sorted(got) == [0, 2] and got[2] == rows[2] and got[0] == rows[0]
