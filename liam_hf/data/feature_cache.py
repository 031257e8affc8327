"""Frozen-CLIP feature cache (docs/design.md 4.4).

Text and frame embeddings of a dataset, keyed by the backbone.

``build_feature_cache`` runs any ``encoder`` that has ``get_text_features(input_ids (N, 77)) -> (N, D)``,
``get_image_features(pixel_values (N, 3, S, S)) -> (N, D)`` and ``clip_fingerprint(processor) -> str`` (a
``LiamForActionPrediction`` is one; for ``"token"`` granularity also ``get_text_token_features(input_ids)
-> ((N, 77, D), valid (N, 77))``) over the rows of an ALFRED dataset, tokenising and preprocessing with the
processor (``tokenize_instruction``, ``preprocess_images``), and saves a ``datasets`` dataset with
``save_to_disk`` into a temporary folder renamed into place. Its ``feature_cache.json`` records the
encoder's fingerprint (weights + preprocessing), the granularity and the processor's settings;
``load_feature_cache`` refuses a cache whose fingerprint is not the expected one, naming both.

Each row also records a digest of its content (``content_digest``: the instruction text and the bytes of every
frame), so a cache is used only for rows whose content is the one it was built from: replacing instructions or
frames under the same row keys makes those rows missing, never silently served old features.

This module never imports model code: the encoder is duck-typed.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
import uuid
from collections import deque
from collections.abc import Iterable, Iterator, Mapping, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import datasets
import numpy as np
from tqdm.auto import tqdm

from liam_hf.data.atomic import atomic_directory
from liam_hf.data.instructions import instruction_of
from liam_hf.data.text_cache import padded_text
from liam_hf.processing.processing_liam import GRANULARITIES

INFO_FILE = "feature_cache.json"
FORMAT_VERSION = 2  # 2: a content digest per row


class FeatureCacheMismatchError(ValueError):
    """A feature cache made by another backbone (or granularity) than the one asked for."""


def cache_features(dim: int) -> datasets.Features:
    """Columns of a cache: the row key and (m, D) text / (T, D) frame embeddings, float32."""
    return datasets.Features(
        {
            "task_id": datasets.Value("string"),
            "trial": datasets.Value("string"),
            "split": datasets.Value("string"),
            "annotation_index": datasets.Value("int32"),
            "content": datasets.Value("string"),
            "text_embeds": datasets.Array2D(shape=(None, dim), dtype="float32"),
            "image_embeds": datasets.Array2D(shape=(None, dim), dtype="float32"),
        }
    )


def processor_settings(processor: Any) -> dict[str, Any]:
    """The preprocessing settings of a processor that change the features (recorded in the cache)."""
    keys = (
        "image_size",
        "image_mean",
        "image_std",
        "interpolation",
        "resize_mode",
        "fill_color",
        "context_length",
        "clip_model_name",
    )
    return {k: getattr(processor, k) for k in keys if hasattr(processor, k)}


def _frame_bytes(frame: Any) -> bytes:
    """The bytes a frame's features depend on: the encoded file, or the decoded pixels with size and mode."""
    if isinstance(frame, Mapping):
        if frame.get("bytes"):
            return bytes(frame["bytes"])
        return Path(frame["path"]).read_bytes()
    if isinstance(frame, (str, os.PathLike)):
        return Path(frame).read_bytes()
    if hasattr(frame, "tobytes") and hasattr(frame, "mode"):  # a PIL image
        return f"{frame.mode}:{frame.size}:".encode() + frame.tobytes()
    return np.ascontiguousarray(frame).tobytes()


def content_digest(row: Mapping[str, Any], memo: dict[tuple[str, ...], list[bytes]] | None = None) -> str:
    """sha256 over a row's instruction (goal, steps) and the sha256 of each frame's bytes, in order.

    ``memo`` (frame files -> their hashes), shared across calls, reads the files that rows share (a trial's
    annotations) once; frames given by bytes or as images are hashed every time.
    """
    frames = row.get("frames") or []
    files = _frame_files(frames) if memo is not None else None
    if files is None:
        return _digest_with(row, _frame_hashes(frames))
    if files not in memo:
        memo[files] = _frame_hashes(frames)
    return _digest_with(row, memo[files])


def _frame_hashes(frames: Sequence[Any]) -> list[bytes]:
    return [hashlib.sha256(_frame_bytes(f)).digest() for f in frames]


def _frame_files(frames: Sequence[Any]) -> tuple[str, ...] | None:
    """The files of frames given only by path (a trial's annotation rows share them), else None."""
    paths = []
    for f in frames:
        if not isinstance(f, Mapping) or f.get("bytes") or not f.get("path"):
            return None
        paths.append(str(f["path"]))
    return tuple(paths)


def _to_numpy(x: Any) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().to("cpu").float().numpy()
    return np.asarray(x, dtype=np.float32)


class _Encoder:
    """Runs the duck-typed encoder in no-grad mode (optionally under CPU/GPU autocast), in batches."""

    def __init__(
        self,
        encoder: Any,
        processor: Any,
        granularity: str,
        batch_size: int,
        device: Any,
        autocast_dtype: Any,
        text_lookup: Any = None,
    ) -> None:
        self.encoder, self.processor, self.granularity = encoder, processor, granularity
        self.text_lookup = text_lookup  # a TextLookup serving word / sentence features, or None
        self.batch_size, self.device, self.autocast_dtype = batch_size, device, autocast_dtype
        if granularity == "token" and not hasattr(encoder, "get_text_token_features"):
            raise TypeError("granularity 'token' needs encoder.get_text_token_features(input_ids)")

    def _run(self, fn: Any, x: Any) -> Any:
        import torch

        if self.device is not None:
            x = x.to(self.device)
        with torch.no_grad():
            if self.autocast_dtype is not None:
                device_type = "cuda" if x.device.type == "cuda" else "cpu"
                with torch.autocast(device_type, dtype=self.autocast_dtype):
                    return fn(x)
            return fn(x)

    def text(self, row: Mapping[str, Any]) -> np.ndarray:
        if self.text_lookup is not None:
            return self.text_lookup.text(row)
        ids = self.processor.tokenize_instruction(instruction_of(row), self.granularity)
        outs = []
        for i in range(0, ids.shape[0], self.batch_size):
            chunk = ids[i : i + self.batch_size]
            if self.granularity == "token":
                feats, valid = self._run(self.encoder.get_text_token_features, chunk)
                feats, valid = (
                    _to_numpy(feats),
                    np.asarray(valid.detach().cpu() if hasattr(valid, "detach") else valid),
                )
                outs.append(feats[valid.astype(bool)])
            else:
                outs.append(_to_numpy(self._run(self.encoder.get_text_features, chunk)))
        return np.concatenate(outs, 0)

    def images(self, pixels: Any) -> np.ndarray | None:
        """(T, D) features of preprocessed frames (T, 3, S, S), in batches; None without frames."""
        if pixels is None or len(pixels) == 0:
            return None
        outs = [
            _to_numpy(self._run(self.encoder.get_image_features, pixels[i : i + self.batch_size]))
            for i in range(0, len(pixels), self.batch_size)
        ]
        return np.concatenate(outs, 0)


@dataclass
class _TrialFrames:
    """A trial's frames made ready for the image tower: pixel values and the sha256 of each frame's bytes."""

    pixels: Any
    hashes: list[bytes]


def _prepare_frames(processor: Any, frames: list[Any]) -> _TrialFrames:
    """Decode and preprocess a trial's frames and hash their bytes (runs in the prefetch thread)."""
    from liam_hf.data.frames import pixel_values

    pixels = pixel_values(processor, frames) if frames else None
    return _TrialFrames(pixels, [hashlib.sha256(_frame_bytes(f)).digest() for f in frames])


def _trial_key(row: Mapping[str, Any]) -> tuple[Any, Any]:
    return (row.get("split"), row.get("trial") or row["task_id"])


def _with_frames(
    rows: Iterable[Mapping[str, Any]], processor: Any
) -> Iterator[tuple[Mapping[str, Any], _TrialFrames | None]]:
    """(row, frames) in order; frames for the first row of each trial (its annotations share them), else None.

    The frames of the next row are decoded and preprocessed in a background thread while the caller encodes
    the current one (PNG decoding and resizing release the GIL), so the image tower does not wait for them.
    Errors of the background work are raised here, unchanged, at the row they belong to.
    """
    pending: deque[tuple[Mapping[str, Any], Future | None]] = deque()
    last_key: Any = None

    def oldest() -> tuple[Mapping[str, Any], _TrialFrames | None]:
        row, job = pending.popleft()
        return row, None if job is None else job.result()

    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="liam-feature-frames") as pool:
        try:
            for row in rows:
                key, job = _trial_key(row), None
                if key != last_key:
                    last_key = key
                    job = pool.submit(_prepare_frames, processor, list(row.get("frames") or []))
                pending.append((row, job))
                if len(pending) > 1:
                    yield oldest()
            while pending:
                yield oldest()
        finally:
            for _, job in pending:  # stopped early (an error): no work left behind
                if job is not None:
                    job.cancel()


@dataclass
class _Waiting:
    """A row waiting for its trial's frames to pass the image tower: the features so far, how many to go."""

    row: Mapping[str, Any]
    frames: _TrialFrames | None  # the trial's frames on its first row, None on the rows that share them
    chunks: list[np.ndarray]
    missing: int


def _encoded_rows(
    rows: Iterable[Mapping[str, Any]], enc: _Encoder
) -> Iterator[tuple[Mapping[str, Any], _TrialFrames | None, np.ndarray | None]]:
    """(row, its trial's frames on the trial's first row, their features) in order.

    The frames of consecutive trials go to the image tower together in full batches of `enc.batch_size`
    (only the very last batch may be shorter): per-trial batches left most batches part-empty, and the
    tower's matmuls run far below their speed on a few rows.
    """
    import torch

    waiting: deque[_Waiting] = deque()
    queued: list[Any] = []  # pixel tensors not encoded yet, oldest first

    def encode(n: int) -> None:
        pixels = torch.cat(queued) if len(queued) > 1 else queued[0]
        queued[:] = [pixels[n:]] if n < len(pixels) else []
        features, used = enc.images(pixels[:n]), 0
        for entry in waiting:
            take = min(entry.missing, n - used)
            if take:
                entry.chunks.append(features[used : used + take])
                entry.missing, used = entry.missing - take, used + take

    def done() -> Iterator[tuple[Mapping[str, Any], _TrialFrames | None, np.ndarray | None]]:
        while waiting and waiting[0].missing == 0:
            entry = waiting.popleft()
            yield entry.row, entry.frames, np.concatenate(entry.chunks, 0) if entry.chunks else None

    for row, frames in _with_frames(rows, enc.processor):
        count = 0 if frames is None or frames.pixels is None else len(frames.pixels)
        waiting.append(_Waiting(row, frames, [], count))
        if count:
            queued.append(frames.pixels)
        while sum(len(p) for p in queued) >= enc.batch_size:
            encode(enc.batch_size)
        yield from done()
    if queued:
        encode(sum(len(p) for p in queued))
    yield from done()


def _cache_rows(
    rows: Iterable[Mapping[str, Any]], enc: _Encoder, dim_box: list[int], counts: dict[str, int]
) -> Iterator[dict[str, Any]]:
    last_images, last_hashes = None, None
    total = len(rows) if hasattr(rows, "__len__") else None
    for row, frames, images in tqdm(
        _encoded_rows(rows, enc), total=total, desc="feature cache", unit="row", disable=None
    ):  # None: off without a tty
        text = enc.text(row)
        dim_box[0] = text.shape[1]
        if frames is not None:  # the first row of a trial: its frames, encoded once
            last_images, last_hashes = images, frames.hashes
        images = last_images if last_images is not None else np.zeros((0, text.shape[1]), np.float32)
        counts["rows"] += 1
        counts["frames"] += len(images)
        yield {
            "task_id": row["task_id"],
            "trial": row.get("trial") or row["task_id"],
            "split": row.get("split") or "",
            "annotation_index": int(row["annotation_index"]),
            "content": _digest_with(row, last_hashes),
            "text_embeds": text,
            "image_embeds": images,
        }


def _digest_with(row: Mapping[str, Any], frame_hashes: list[bytes] | None) -> str:
    """content_digest of a row whose frame hashes are known (the trial's, computed once)."""
    digest = hashlib.sha256(json.dumps(instruction_of(row), ensure_ascii=False).encode())
    for h in frame_hashes or []:
        digest.update(h)
    return digest.hexdigest()


def _probe_dim(encoder: Any, processor: Any, granularity: str) -> int:
    enc = _Encoder(encoder, processor, granularity, 1, None, None)
    return int(enc.text({"goal": "probe", "instructions": []}).shape[1])


def build_feature_cache(
    dataset: Iterable[Mapping[str, Any]],
    encoder: Any,
    processor: Any,
    out_dir: str | os.PathLike,
    *,
    granularity: str | None = None,
    batch_size: int = 64,
    device: Any = None,
    autocast_dtype: Any = None,
    overwrite: bool = False,
    text_lookup: Any = None,
    fingerprint: str | None = None,
) -> Path:
    """Encode every row's instruction (at ``granularity``) and frames; save to ``out_dir`` atomically.

    ``dataset``: rows of ``load_alfred`` (a Dataset or an IterableDataset). ``granularity`` defaults to the
    processor's ``language_granularity``. ``autocast_dtype`` (e.g. torch.bfloat16) speeds up CPU encoding;
    features are stored as float32. ``text_lookup`` (a ``liam_hf.data.text_cache.TextLookup``) serves word /
    sentence text features instead of running the text tower per row. ``fingerprint``: the encoder's
    ``clip_fingerprint(processor)`` when the caller has just computed it (training names the cache folder by
    it), so the weights are not hashed a second time; by default they are hashed beside the encoding. Returns
    the cache folder.
    """
    granularity = granularity or getattr(processor, "language_granularity", "word")
    if granularity not in GRANULARITIES:
        raise ValueError(f"granularity must be one of {GRANULARITIES}, got {granularity!r}")
    out = Path(out_dir)
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} exists; pass overwrite=True to replace it")
    if not callable(getattr(encoder, "clip_fingerprint", None)):
        raise TypeError(f"the encoder ({type(encoder).__name__}) needs clip_fingerprint(processor) -> str")
    start = time.time()
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="liam-fingerprint") as pool:
        # hashing the weights (0.5 s for a ViT-B-32) runs beside the encoding; nothing changes them meanwhile
        if fingerprint is None:
            hashed = pool.submit(encoder.clip_fingerprint, processor)
        else:
            hashed = Future()
            hashed.set_result(fingerprint)
        dim = _probe_dim(encoder, processor, granularity)
        enc = _Encoder(encoder, processor, granularity, batch_size, device, autocast_dtype, text_lookup)
        return _build(dataset, enc, dim, out, hashed, start)


def _build(dataset: Any, enc: _Encoder, dim: int, out: Path, fingerprint: Future, start: float) -> Path:
    """Encode every row into a temporary folder, write its info, and move it into place."""
    processor, granularity = enc.processor, enc.granularity
    counts = {"rows": 0, "frames": 0}
    with atomic_directory(out) as tmp:
        dim_box = [dim]
        try:
            built = datasets.Dataset.from_generator(
                _cache_rows,
                features=cache_features(dim),
                cache_dir=str(tmp / "_build"),
                gen_kwargs={"rows": dataset, "enc": enc, "dim_box": dim_box, "counts": counts},
                fingerprint=uuid.uuid4().hex,
            )
        except datasets.exceptions.DatasetGenerationError as exc:  # the encoder's / reader's own error
            if exc.__cause__ is not None:
                raise exc.__cause__ from None
            raise
        built.save_to_disk(str(tmp / "data"))
        del built
        shutil.rmtree(tmp / "_build", ignore_errors=True)
        info = {
            "format_version": FORMAT_VERSION,
            "fingerprint": str(fingerprint.result()),
            "granularity": granularity,
            "dim": dim,
            "processor": processor_settings(processor),
            "processor_fingerprint": hashlib.sha256(
                json.dumps(processor_settings(processor), sort_keys=True, default=str).encode()
            ).hexdigest(),
            "num_rows": counts["rows"],
            "num_frames": counts["frames"],
            "seconds": round(time.time() - start, 2),
        }
        (tmp / INFO_FILE).write_text(json.dumps(info, indent=2, default=str), encoding="utf-8")
    return out


def read_cache_info(path: str | os.PathLike) -> dict[str, Any]:
    """The ``feature_cache.json`` of a cache folder (fingerprint, granularity, dim, processor settings)."""
    info_file = Path(path) / INFO_FILE
    if not info_file.is_file():
        raise FileNotFoundError(
            f"{path}: not a feature cache (no {INFO_FILE}; build it with build_feature_cache)"
        )
    return json.loads(info_file.read_text(encoding="utf-8"))


def load_feature_cache(
    path: str | os.PathLike, expected_fingerprint: str, *, granularity: str | None = None
) -> datasets.Dataset:
    """Load a cache made by the backbone with ``expected_fingerprint`` (and ``granularity`` when given).

    Raises FeatureCacheMismatchError naming both fingerprints when the cache was made by another backbone.
    """
    info = read_cache_info(path)
    if info.get("format_version") != FORMAT_VERSION:
        raise FeatureCacheMismatchError(
            f"feature cache {path} has format version {info.get('format_version')!r}, this version reads "
            f"{FORMAT_VERSION} (rows keyed by content); rebuild it with build_feature_cache"
        )
    if info.get("fingerprint") != expected_fingerprint:
        raise FeatureCacheMismatchError(
            f"feature cache {path} was built with backbone fingerprint {info.get('fingerprint')!r}, but the "
            f"model's CLIP fingerprint is {expected_fingerprint!r}: the features belong to another backbone "
            "or preprocessing; rebuild the cache with build_feature_cache for this model"
        )
    if granularity is not None and info.get("granularity") != granularity:
        raise FeatureCacheMismatchError(
            f"feature cache {path} holds {info.get('granularity')!r}-granularity text features, but "
            f"{granularity!r} was asked for; rebuild it with granularity={granularity!r}"
        )
    return datasets.load_from_disk(str(Path(path) / "data"))


class _MatrixColumn:
    """Rows of an (n, None, D) float32 Array2D column as (T, D) numpy arrays, read from the Arrow buffers.

    datasets' numpy formatting converts such a row list by list (about a millisecond a row); here a row is
    copied from a slice of its chunk's flat values, found by the chunk's two offset arrays.
    """

    def __init__(self, cache: datasets.Dataset, name: str) -> None:
        self.dim = int(cache.features[name].shape[1])
        self.chunks, starts = [], [0]
        for chunk in cache.data.table.column(name).chunks:
            storage = chunk.storage  # list<list<float>>: rows of frames of D values
            if storage.null_count or storage.values.null_count:
                raise ValueError(f"feature cache column {name!r} holds missing rows")
            rows_at = storage.offsets.to_numpy()
            values_at = storage.values.offsets.to_numpy()
            flat = storage.values.values.to_numpy(zero_copy_only=False)
            self.chunks.append((rows_at, values_at, flat))
            starts.append(starts[-1] + len(chunk))
        self.starts = np.asarray(starts)

    def __getitem__(self, i: int) -> np.ndarray:
        c = int(np.searchsorted(self.starts, i, side="right")) - 1
        rows_at, values_at, flat = self.chunks[c]
        j = i - int(self.starts[c])
        begin, end = values_at[rows_at[j]], values_at[rows_at[j + 1]]
        return flat[begin:end].reshape(-1, self.dim).copy()  # the caller's own array, not the cache's buffer


class FeatureLookup:
    """Cached features of a row, found by (split, trial, annotation_index).

    Numpy (m, D) text, (T, D) images.
    """

    def __init__(self, cache: datasets.Dataset) -> None:
        if cache._indices is not None:  # a selection or shuffle: rows in the order it shows them
            cache = cache.flatten_indices()
        self.columns = {name: _MatrixColumn(cache, name) for name in ("text_embeds", "image_embeds")}
        keys = cache.select_columns(["split", "trial", "annotation_index", "content"])
        self.index = {(r["split"], r["trial"], int(r["annotation_index"])): i for i, r in enumerate(keys)}
        self.content = list(keys["content"])

    @staticmethod
    def key(row: Mapping[str, Any]) -> tuple[str, str, int]:
        """The key of a row in the cache: (split, trial, annotation_index)."""
        return (row.get("split") or "", row.get("trial") or row["task_id"], int(row["annotation_index"]))

    def uncovered(self, rows: Iterable[Mapping[str, Any]]) -> list[tuple[str, str, int]]:
        """Keys of the rows this cache cannot serve.

        Absent, or cached from other content (instruction or frames changed since the cache was built).
        """
        out: list[tuple[str, str, int]] = []
        memo: dict[tuple[str, ...], list[bytes]] = {}
        for row in rows:
            key = self.key(row)
            i = self.index.get(key)
            if i is None or self.content[i] != content_digest(row, memo):
                out.append(key)
        return out

    def __contains__(self, row: Mapping[str, Any]) -> bool:
        return self.key(row) in self.index

    def __len__(self) -> int:
        return len(self.index)

    def __call__(self, row: Mapping[str, Any]) -> dict[str, np.ndarray]:
        """The cached features of `row` as float32 arrays; KeyError naming the key when it is not cached."""
        key = self.key(row)
        if key not in self.index:
            raise KeyError(f"no cached features for {key} (split, trial, annotation_index)")
        i = self.index[key]
        return {name: column[i] for name, column in self.columns.items()}

    def batch(
        self,
        rows: Sequence[Mapping[str, Any]],
        lengths: Sequence[int] | None = None,
        *,
        images: bool = True,
        text: bool = True,
    ) -> dict[str, Any]:
        """Model inputs for a batch from the cache.

        ``text_embeds`` (B, m, D) + ``text_attention_mask`` (B, m), and ``image_embeds`` (B, T, D) cut to
        ``lengths`` (default: each row's cached frames), zero-padded.
        """
        import torch

        items = [self(r) for r in rows]
        out: dict[str, Any] = {}
        if text:
            dim = items[0]["text_embeds"].shape[1] if items else 0
            out.update(padded_text([it["text_embeds"] for it in items], dim))
        if images:
            lengths = [len(it["image_embeds"]) for it in items] if lengths is None else list(lengths)
            dim = items[0]["image_embeds"].shape[1] if items else 0
            embeds = np.zeros((len(items), max(lengths, default=0), dim), np.float32)
            for i, (it, n) in enumerate(zip(items, lengths, strict=True)):
                if len(it["image_embeds"]) < n:
                    raise ValueError(
                        f"feature cache has {len(it['image_embeds'])} frame embeddings for "
                        f"{self.key(rows[i])}, {n} steps were asked for (rows without frames need "
                        "use_images=False)"
                    )
                embeds[i, :n] = it["image_embeds"][:n]
            out["image_embeds"] = torch.from_numpy(embeds)
        return out
