"""Pure-torch reference backend: the readable statement of docs/spec.md and the oracle.

Vectorised torch that runs on CPU and CUDA tensors. It may synchronise with the host (it
reads candidate counts to size its chunks). Attention work is split into chunks of queries
whose padded candidate block holds at most ``CHUNK_ELEMENTS`` gathered elements, so its
extra memory stays bounded by a few times ``CHUNK_ELEMENTS * itemsize`` whatever T is.
"""

from __future__ import annotations

import torch

from .bucket_sort import bucket_sort
from .cylinder_bin import cylinder_bin
from .window_neighbors import window_neighbors
from .windowed_attention import windowed_attention_bwd, windowed_attention_fwd

__all__ = [
    "availability",
    "bucket_sort",
    "cylinder_bin",
    "window_neighbors",
    "windowed_attention_bwd",
    "windowed_attention_fwd",
]


def availability(device: torch.device) -> str | None:
    """The reference runs wherever torch runs."""
    return None
