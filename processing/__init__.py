"""LIAM processor and the ALFRED vocabularies (docs/design.md 3, 6).

Self-contained, copied beside saved weights.
"""

from .processing_liam import *
from .processing_liam import LiamProcessor, __all__  # noqa: F401

# `save_pretrained` writes auto_map and copies processing_liam.py however the class was imported
LiamProcessor.register_for_auto_class("AutoProcessor")
