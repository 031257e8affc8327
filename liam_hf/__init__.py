"""liam-hf: LIAM for ALFRED as a Hugging Face model package.

Importing `liam_hf` registers LIAM with `AutoConfig`, `AutoModel`, `AutoModelForPreTraining` and
`AutoProcessor` (DESIGN 3).
"""

from liam_hf.agent import AgentStep, LiamAgent
from liam_hf.hub import register_auto_classes as _register_auto_classes
from liam_hf.modeling.configuration_liam import LiamConfig
from liam_hf.modeling.modeling_liam import LiamForActionPrediction, LiamForContrastivePretraining
from liam_hf.processing.processing_liam import LiamProcessor

_register_auto_classes()

__all__ = [
    "AgentStep",
    "LiamAgent",
    "LiamConfig",
    "LiamForActionPrediction",
    "LiamForContrastivePretraining",
    "LiamProcessor",
]
__version__ = "0.1.0"
