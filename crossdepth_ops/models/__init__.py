"""Networks built from crossdepth_ops.nn: the ViT encoder, the DPT decoder, CrossDepthNet."""

from crossdepth_ops.models.crossdepth import CrossDepthNet, CrossDepthOutput
from crossdepth_ops.models.dpt import DPTDecoder
from crossdepth_ops.models.vit import LoRALinear, VisionTransformer, vit_b16, vit_s16

__all__ = [
    "CrossDepthNet",
    "CrossDepthOutput",
    "DPTDecoder",
    "LoRALinear",
    "VisionTransformer",
    "vit_b16",
    "vit_s16",
]
