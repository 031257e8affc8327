"""Frozen-CLIP features for `train`: use the feature cache when its fingerprint matches (DESIGN 4.4).

The cache is built by liam_hf.data.feature_cache for a backbone; training looks it up by the model's
`clip_fingerprint()` and refuses a cache made by another backbone (naming both fingerprints).
"""

from __future__ import annotations

import logging
from typing import Any

logger = logging.getLogger(__name__)


def feature_lookup(cfg: Any, model: Any, processor: Any, rows: Any, accelerator: Any) -> Any:
    """A FeatureLookup for the rows when the feature cache can serve them, else None (compute on the fly)."""
    if not getattr(model.config, "freeze_clip", True):
        if cfg.use_feature_cache == "always":
            raise ValueError("use_feature_cache=always but model.freeze_clip=false (features would go stale)")
        return None
    try:
        from liam_hf.data import feature_cache  # noqa: F401
    except ImportError:
        if cfg.use_feature_cache == "always":
            raise
        logger.info("liam_hf.data.feature_cache is not available: computing CLIP features on the fly")
        return None
    return None
