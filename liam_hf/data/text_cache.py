"""Text features keyed by the token row: the feature of each distinct text unit, encoded once per backbone.

At "word" and "sentence" granularity every unit (a word, a sentence) is encoded on its own, so its feature is
a
function of its token row and the backbone only. ALFRED's 1.9 M word tokens are about 4,100 distinct words:
``TextFeatureStore`` keeps one feature per distinct row, in a folder per backbone fingerprint
(``<root>/<fingerprint>``), so an entry can never go stale (its key is the token row itself, the folder is the
weights), and any run, training or evaluation, on the same backbone shares it.

``encode_missing`` encodes the rows a store lacks, sorted by length and batched, each batch cut to its longest
row (``get_text_features_trimmed``: the text tower is causal and read at the end token, so the features are
the ones of the full 77-token rows). New features are appended as safetensors shards written under a
temporary name and renamed into place: a killed build leaves complete shards only, and the next run encodes
what is still missing.

This module never imports model code: the encoder is duck-typed (``clip_fingerprint(processor)``,
``get_text_features(ids)`` and optionally ``get_text_features_trimmed(ids)``).
"""

from __future__ import annotations

import json
import os
import uuid
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from liam_hf.data.instructions import instruction_of

INFO_FILE = "text_cache.json"
FORMAT_VERSION = 1
SHARD_PREFIX = "shard-"
SHARD_SUFFIX = ".safetensors"
ROW_GRANULARITIES = ("word", "sentence")  # the granularities whose units are encoded one row at a time
CACHE_ENV = "LIAM_HF_TEXT_CACHE"


class TextCacheMismatchError(ValueError):
    """A text-feature folder made by another backbone (or context length) than the one asked for."""


def default_text_cache_root() -> Path:
    """``$LIAM_HF_TEXT_CACHE``, else ``$XDG_CACHE_HOME/liam_hf/text_features`` (``~/.cache`` by default)."""
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV])
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "liam_hf" / "text_features"


def row_key(ids: np.ndarray) -> bytes:
    """The key of one token row: its ids up to the last non-zero one, as int32 bytes."""
    nonzero = np.flatnonzero(ids)
    end = int(nonzero[-1]) + 1 if nonzero.size else 0
    return np.asarray(ids[:end], dtype=np.int32).tobytes()


def _row_lengths(ids: np.ndarray) -> np.ndarray:
    positions = np.arange(ids.shape[1])
    return np.where(ids != 0, positions, -1).max(axis=1) + 1


class TextFeatureStore:
    """Features (D,) of distinct token rows of one backbone, kept in ``path`` (one folder per fingerprint)."""

    def __init__(self, path: str | os.PathLike, fingerprint: str, context_length: int) -> None:
        self.path, self.fingerprint, self.context_length = Path(path), str(fingerprint), int(context_length)
        self.index: dict[bytes, int] = {}
        self._chunks: list[np.ndarray] = []
        self._features: np.ndarray | None = None
        self.dim: int | None = None
        self._check_or_write_info()
        self.reload()

    @classmethod
    def for_encoder(
        cls, encoder: Any, processor: Any, root: str | os.PathLike | None = None
    ) -> TextFeatureStore:
        """The store of ``encoder``'s backbone fed by ``processor`` under ``root``.

        The fingerprint covers both; ``root`` defaults to ``default_text_cache_root()``.
        """
        fingerprint = str(encoder.clip_fingerprint(processor))
        root = Path(root) if root is not None else default_text_cache_root()
        return cls(root / fingerprint, fingerprint, int(processor.context_length))

    def _check_or_write_info(self) -> None:
        info_file = self.path / INFO_FILE
        want = {
            "format_version": FORMAT_VERSION,
            "fingerprint": self.fingerprint,
            "context_length": self.context_length,
        }
        if info_file.is_file():
            info = json.loads(info_file.read_text(encoding="utf-8"))
            for key, value in want.items():
                if info.get(key) != value:
                    raise TextCacheMismatchError(
                        f"text feature cache {self.path} has {key}={info.get(key)!r}, but {value!r} was "
                        "asked for: it belongs to another backbone or format; point the cache elsewhere "
                        "or delete that folder"
                    )
            return
        self.path.mkdir(parents=True, exist_ok=True)
        tmp = self.path / f".{INFO_FILE}.{uuid.uuid4().hex}.tmp"
        tmp.write_text(json.dumps(want, indent=2), encoding="utf-8")
        os.replace(tmp, info_file)

    def _shards(self) -> list[Path]:
        return sorted(
            p for p in self.path.glob(f"{SHARD_PREFIX}*{SHARD_SUFFIX}") if not p.name.startswith(".")
        )

    def reload(self) -> None:
        """Read every complete shard (a row found in two shards keeps its first feature)."""
        from safetensors.numpy import load_file

        self.index, self._chunks, self._features = {}, [], None
        count = 0
        for shard in self._shards():
            tensors = load_file(str(shard))
            ids, feats = tensors["input_ids"], tensors["features"]
            if ids.ndim != 2 or feats.ndim != 2 or len(ids) != len(feats):
                raise ValueError(f"{shard}: expected input_ids (N, L) and features (N, D) of one length")
            if self.dim is not None and feats.shape[1] != self.dim:
                raise ValueError(f"{shard}: features of width {feats.shape[1]}, the others {self.dim}")
            self.dim = int(feats.shape[1])
            for i, row in enumerate(ids):
                self.index.setdefault(row_key(row), count + i)
            self._chunks.append(feats.astype(np.float32, copy=False))
            count += len(ids)

    @property
    def features(self) -> np.ndarray:
        """All stored features (N, D), in index order."""
        if self._features is None:
            if not self._chunks:
                return np.zeros((0, self.dim or 0), np.float32)
            self._features = np.concatenate(self._chunks, 0)
            self._chunks = [self._features]
        return self._features

    def __len__(self) -> int:
        return len(self.index)

    def missing(self, ids: np.ndarray) -> np.ndarray:
        """The distinct rows of ``ids`` (N, L) that the store lacks, (n, L) int64."""
        seen: dict[bytes, np.ndarray] = {}
        for row in np.asarray(ids):
            key = row_key(row)
            if key not in self.index and key not in seen:
                seen[key] = row
        if not seen:
            return np.zeros((0, np.asarray(ids).shape[-1] if np.asarray(ids).ndim == 2 else 0), np.int64)
        return np.stack(list(seen.values())).astype(np.int64)

    def add(self, ids: np.ndarray, features: np.ndarray) -> Path:
        """Append (ids (n, L), features (n, D)) as one shard, written atomically."""
        from safetensors.numpy import save_file

        ids = np.ascontiguousarray(ids, dtype=np.int32)
        features = np.ascontiguousarray(features, dtype=np.float32)
        if len(ids) != len(features) or features.ndim != 2:
            raise ValueError(f"expected (n, L) ids and (n, D) features, got {ids.shape} and {features.shape}")
        name = f"{SHARD_PREFIX}{len(self._shards()):05d}-{uuid.uuid4().hex[:8]}{SHARD_SUFFIX}"
        tmp = self.path / f".{name}.tmp"
        save_file({"input_ids": ids, "features": features}, str(tmp))
        os.replace(tmp, self.path / name)
        base = sum(len(c) for c in self._chunks)
        self._chunks = [*self._chunks, features]
        self._features = None
        self.dim = int(features.shape[1])
        for i, row in enumerate(ids):
            self.index.setdefault(row_key(row), base + i)
        return self.path / name

    def lookup(self, ids: np.ndarray) -> np.ndarray:
        """Features (N, D) of the rows ``ids`` (N, L); KeyError when one is not stored."""
        keys = [row_key(row) for row in np.asarray(ids)]
        try:
            positions = [self.index[k] for k in keys]
        except KeyError:
            absent = sum(1 for k in keys if k not in self.index)
            raise KeyError(
                f"{absent} of {len(keys)} token rows have no feature in {self.path} (encode_missing first)"
            ) from None
        return self.features[np.asarray(positions, dtype=np.int64)] if keys else self.features[:0]


def encode_missing(
    store: TextFeatureStore,
    ids: np.ndarray,
    encoder: Any,
    *,
    batch_size: int = 256,
    shard_rows: int = 8192,
    device: Any = None,
    autocast_dtype: Any = None,
) -> int:
    """Encode the distinct rows of ``ids`` (N, L) that ``store`` lacks; returns how many were encoded.

    Rows are sorted by length so each batch is cut to a row length close to its own; features are float32.
    """
    import torch

    todo = store.missing(ids)
    if not len(todo):
        return 0
    todo = todo[np.argsort(_row_lengths(todo), kind="stable")]
    fn = getattr(encoder, "get_text_features_trimmed", None) or encoder.get_text_features
    pending_ids: list[np.ndarray] = []
    pending: list[np.ndarray] = []
    for start in range(0, len(todo), batch_size):
        chunk = torch.from_numpy(todo[start : start + batch_size])
        if device is not None:
            chunk = chunk.to(device)
        with torch.no_grad():
            if autocast_dtype is not None:
                with torch.autocast("cuda" if chunk.device.type == "cuda" else "cpu", dtype=autocast_dtype):
                    feats = fn(chunk)
            else:
                feats = fn(chunk)
        pending_ids.append(todo[start : start + batch_size])
        pending.append(feats.detach().to("cpu").float().numpy())
        if sum(len(p) for p in pending) >= shard_rows or start + batch_size >= len(todo):
            store.add(np.concatenate(pending_ids), np.concatenate(pending))
            pending_ids, pending = [], []
    return len(todo)


def distinct_units(rows: Iterable[Mapping[str, Any]], processor: Any, granularity: str) -> list[str]:
    """The distinct text units (words or sentences) of the rows' instructions, in order of appearance."""
    if granularity not in ROW_GRANULARITIES:
        raise ValueError(f"the text cache serves {ROW_GRANULARITIES} granularity, not {granularity!r}")
    seen: dict[str, None] = {}
    for r in rows:
        seen.update(dict.fromkeys(processor.split_instruction(instruction_of(r), granularity)))
    return list(seen)


def padded_text(items: Sequence[np.ndarray], dim: int) -> dict[str, Any]:
    """Per-row (m_i, D) features -> zero-padded ``text_embeds`` (B, m, D), ``text_attention_mask`` (B, m)."""
    import torch

    m = max((len(it) for it in items), default=0)
    embeds = np.zeros((len(items), m, dim), np.float32)
    mask = np.zeros((len(items), m), np.int64)
    for i, it in enumerate(items):
        embeds[i, : len(it)] = it
        mask[i, : len(it)] = 1
    return {"text_embeds": torch.from_numpy(embeds), "text_attention_mask": torch.from_numpy(mask)}


class TextLookup:
    """Model inputs ``text_embeds`` (B, m, D) + ``text_attention_mask`` (B, m) for rows, from a store.

    Has the ``batch`` interface of ``FeatureLookup`` (text only): a collator given it never tokenises for the
    text tower, and no text tower runs.
    """

    def __init__(self, store: TextFeatureStore, processor: Any, granularity: str) -> None:
        if granularity not in ROW_GRANULARITIES:
            raise ValueError(f"the text cache serves {ROW_GRANULARITIES} granularity, not {granularity!r}")
        self.store, self.processor, self.granularity = store, processor, granularity
        self._unit_index: dict[str, int] = {}

    def text(self, row: Mapping[str, Any]) -> np.ndarray:
        """(m, D) features of one row's text units (each distinct unit is tokenised once per lookup)."""
        units = self.processor.split_instruction(instruction_of(row), self.granularity)
        new = [u for u in dict.fromkeys(units) if u not in self._unit_index]
        if new:
            ids = np.asarray(self.processor.tokenize_units(new))
            for unit, ids_row in zip(new, ids, strict=True):
                key = row_key(ids_row)
                if key not in self.store.index:
                    raise KeyError(
                        f"text unit {unit!r} has no feature in {self.store.path} (encode_missing first)"
                    )
                self._unit_index[unit] = self.store.index[key]
        return self.store.features[np.asarray([self._unit_index[u] for u in units], dtype=np.int64)]

    def batch(
        self,
        rows: Sequence[Mapping[str, Any]],
        lengths: Sequence[int] | None = None,
        *,
        images: bool = False,
        text: bool = True,
    ) -> dict[str, Any]:
        """``text_embeds`` / ``text_attention_mask`` of a batch (zero-padded); frames are not served."""
        if images:
            raise ValueError("the text cache holds no frame features (use the per-annotation feature cache)")
        if not text:
            return {}
        return padded_text([self.text(r) for r in rows], self.store.dim or 0)


def text_lookup_for(
    rows: Iterable[Mapping[str, Any]],
    encoder: Any,
    processor: Any,
    granularity: str,
    *,
    root: str | os.PathLike | None = None,
    device: Any = None,
    autocast_dtype: Any = None,
) -> TextLookup:
    """A TextLookup covering ``rows``: the backbone's store, with every missing unit encoded first."""
    store = TextFeatureStore.for_encoder(encoder, processor, root)
    if hasattr(rows, "select_columns"):  # a datasets.Dataset: read the text columns only
        rows = rows.select_columns(["goal", "instructions"])
    units = distinct_units(rows, processor, granularity)
    ids = np.asarray(processor.tokenize_units(units)) if units else np.zeros((0, store.context_length))
    encode_missing(store, ids.astype(np.int64), encoder, device=device, autocast_dtype=autocast_dtype)
    return TextLookup(store, processor, granularity)
