"""LIAM processor and the ALFRED vocabularies (docs/design.md 3, 6).

Self-contained, copied beside saved weights.
"""

# the package's public names are processing_liam's, listed once in its __all__
from .processing_liam import *  # noqa: F403 (the re-export of that __all__)
from .processing_liam import LiamProcessor
from .processing_liam import __all__ as __all__

# `save_pretrained` writes auto_map and copies processing_liam.py however the class was imported
LiamProcessor.register_for_auto_class("AutoProcessor")
