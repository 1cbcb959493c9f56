"""Network modules built on the crossdepth_ops ops."""

from crossdepth_ops.nn.attention import CrossImageAttention
from crossdepth_ops.nn.embedding import CameraRayEmbedding
from crossdepth_ops.nn.fusion import CAMFusion

__all__ = ["CAMFusion", "CameraRayEmbedding", "CrossImageAttention"]
