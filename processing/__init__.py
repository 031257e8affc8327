"""LIAM processor and the ALFRED vocabularies (DESIGN 3, 6): self-contained, copied beside saved weights."""

from .processing_liam import *
from .processing_liam import __all__  # noqa: F401
