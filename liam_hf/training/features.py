"""Frozen-CLIP features for `train`: the feature caches of docs/design.md 4.4, used when they match.

- "word" / "sentence" granularity: text features come from the text cache keyed by the token row
  (liam_hf.data.text_cache, one folder per backbone fingerprint under `$LIAM_HF_TEXT_CACHE` or
  `~/.cache/liam_hf/text_features`): only units no run has encoded yet go through the text tower (in fp32),
  so training and evaluation never run it again. Without frames (`use_images=false`) that is all; with
  frames, the per-annotation cache below holds the frame features and takes its text from the text cache.
- "token" granularity and frames: the per-annotation cache. `feature_cache: <dir>` names its folder: built
  there when missing or when it does not cover the training rows, used when it was made by this backbone (the
  model's `clip_fingerprint(processor)`), refused otherwise, naming both fingerprints. Without it, the cache
  lives in `<output_dir>/feature_cache/<split>-<fingerprint>-<granularity>`. A row is covered only when its
  cached content digest (instruction text and frame bytes) equals the row's: edited instructions or frames
  under the same row keys are rebuilt, never served stale.
- `use_feature_cache`: "never" computes CLIP features on the fly; "always" builds/uses the caches; "auto"
  (default) uses what matches, builds the text cache, and builds a per-annotation cache only when the run
  makes at least two passes over the data (building costs about one pass).
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

from liam_hf.precision import model_width, resolve_precision

logger = logging.getLogger(__name__)

_ROW_COLUMNS = ["split", "trial", "annotation_index", "goal", "instructions", "frames"]


class NoText:
    """The lookup of a model with `use_language=false` and no frames: no features at all, no tokenising."""

    def batch(self, rows: Any, lengths: Any = None, *, images: bool = False, text: bool = True) -> dict:
        """No model inputs: the model reads neither language features nor frames."""
        return {}


def cache_dir_for(cfg: Any, fingerprint: str, granularity: str) -> Path:
    """Where the per-annotation cache of this run's training rows lives."""
    if cfg.feature_cache:
        return Path(cfg.feature_cache)
    return Path(cfg.output_dir) / "feature_cache" / f"{cfg.train_split}-{fingerprint[:16]}-{granularity}"


def text_features(model: Any, processor: Any, rows: Any, accelerator: Any = None) -> Any:
    """A TextLookup covering `rows` (word / sentence granularity), encoding the units still missing (fp32)."""
    from liam_hf.data.text_cache import text_lookup_for

    def build() -> Any:
        start = time.perf_counter()
        lookup = text_lookup_for(
            rows,
            model,
            processor,
            model.config.language_granularity,
            device=None if accelerator is None else accelerator.device,
        )
        logger.info(
            "text cache %s: %d units, ready in %.1f s",
            lookup.store.path,
            len(lookup.store),
            time.perf_counter() - start,
        )
        return lookup

    if accelerator is None:
        return build()
    model.to(accelerator.device)
    with accelerator.main_process_first():  # the first process encodes, the others read its shards
        return build()


def _covering_lookup(path: Path, fingerprint: str, granularity: str, rows: Any, named: bool) -> Any:
    """The lookup of the cache at `path` when it serves every row, else None.

    Run once per training start: it hashes every frame of the rows.
    """
    from liam_hf.data.feature_cache import (
        FORMAT_VERSION,
        FeatureLookup,
        load_feature_cache,
        read_cache_info,
    )

    if not (path / "feature_cache.json").is_file():
        return None
    info = read_cache_info(path)
    if info.get("format_version") != FORMAT_VERSION:
        return None
    if named or info.get("fingerprint") == fingerprint:  # a named cache of another backbone raises here
        lookup = FeatureLookup(load_feature_cache(path, fingerprint, granularity=granularity))
        return None if lookup.uncovered(rows.select_columns(_ROW_COLUMNS)) else lookup
    return None


def feature_lookup(
    cfg: Any, model: Any, processor: Any, rows: Any, accelerator: Any, expected_passes: float | None = None
) -> Any:
    """A lookup serving the rows' text (and frame) features, or None to compute them on the fly."""
    import torch

    from liam_hf.data.feature_cache import FeatureLookup, build_feature_cache, load_feature_cache
    from liam_hf.data.text_cache import ROW_GRANULARITIES

    if cfg.use_feature_cache == "never" or cfg.streaming:
        if cfg.use_feature_cache == "always":
            raise ValueError("use_feature_cache=always does not work with streaming data")
        return None
    if not getattr(model.config, "freeze_clip", True):
        if cfg.use_feature_cache == "always":
            raise ValueError(
                "use_feature_cache=always but model.freeze_clip=false (cached features would go stale)"
            )
        return None
    if not getattr(model.config, "use_language", True) and not model.config.use_images:
        return NoText()
    granularity = model.config.language_granularity
    text = text_features(model, processor, rows, accelerator) if granularity in ROW_GRANULARITIES else None
    if text is not None and not model.config.use_images:
        return text
    fingerprint = model.clip_fingerprint(processor)
    path = cache_dir_for(cfg, fingerprint, granularity)
    lookup = _covering_lookup(path, fingerprint, granularity, rows, bool(cfg.feature_cache))
    if lookup is not None:
        return lookup
    build = (
        cfg.use_feature_cache == "always"
        or cfg.feature_cache is not None
        or (expected_passes is not None and expected_passes >= 2)
    )
    if not build:
        logger.info("no matching feature cache for %s: computing CLIP features on the fly", path)
        return None
    precision = resolve_precision(cfg.mixed_precision, width=model_width(model.config))
    dtype = torch.bfloat16 if precision == "bf16" else None
    with accelerator.main_process_first():
        if accelerator.is_main_process:
            model.to(accelerator.device)
            logger.info("building the feature cache %s (%d rows)", path, len(rows))
            path.parent.mkdir(parents=True, exist_ok=True)
            build_feature_cache(
                rows,
                model,
                processor,
                path,
                granularity=granularity,
                device=accelerator.device,
                autocast_dtype=dtype,
                overwrite=True,
                text_lookup=text,
                fingerprint=fingerprint,
            )
    lookup = FeatureLookup(load_feature_cache(path, fingerprint, granularity=granularity))
    missing = lookup.uncovered(rows.select_columns(_ROW_COLUMNS))
    if missing:
        raise ValueError(
            f"feature cache {path} lacks {len(missing)} training rows or holds other content for them "
            f"(e.g. {missing[0]}); delete it or pass --use_feature_cache never"
        )
    return lookup
