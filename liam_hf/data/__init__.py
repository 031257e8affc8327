"""ALFRED data for LIAM (docs/design.md 4).

Reader, semantic maps, Parquet shards / streaming, feature cache, synthetic data.
"""

from liam_hf.data.alfred import FEATURES, AlfredFormatError, SkipReport, list_trials, load_alfred
from liam_hf.data.feature_cache import (
    FeatureCacheMismatchError,
    FeatureLookup,
    build_feature_cache,
    load_feature_cache,
    read_cache_info,
)
from liam_hf.data.maps import dead_reckon, load_precomputed_maps, semantic_maps
from liam_hf.data.parquet import build_alfred_parquet, push_folder_to_hub, split_by_node

__all__ = [
    "FEATURES",
    "AlfredFormatError",
    "FeatureCacheMismatchError",
    "FeatureLookup",
    "SkipReport",
    "build_alfred_parquet",
    "build_feature_cache",
    "dead_reckon",
    "list_trials",
    "load_alfred",
    "load_feature_cache",
    "load_precomputed_maps",
    "push_folder_to_hub",
    "read_cache_info",
    "semantic_maps",
    "split_by_node",
]
