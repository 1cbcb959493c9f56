"""crossdepth_ops: cylinder-binned cross-image windowed attention for surround-view depth.

Pipeline: points -> :func:`cylinder_bin` -> :func:`bucket_sort` (both in
:func:`build_grid`, which returns a :class:`CylinderGrid`) -> :func:`windowed_attention`
(fused, differentiable) or :func:`window_neighbors` (explicit lists). See docs/spec.md.
"""

from .functional import (
    bucket_sort,
    build_grid,
    cylinder_bin,
    window_neighbors,
    windowed_attention,
)
from .grid import CylinderGrid, GridArgs
from .ops.registry import available_backends, backend_unavailable_reason

__version__ = "0.1.0"

__all__ = [
    "CylinderGrid",
    "GridArgs",
    "available_backends",
    "backend_unavailable_reason",
    "bucket_sort",
    "build_grid",
    "cylinder_bin",
    "window_neighbors",
    "windowed_attention",
]
