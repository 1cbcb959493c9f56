"""Benchmark problems: the rigs of docs/spec.md section 5, their grid, random q, k, v, and the
window statistics the report prints next to every timing.

The window geometry here (``window_cells``, ``window_rule``) is written from docs/spec.md
section 3 alone and shares no code with any backend: the report's exactness check and its
neighbour-count check use it as an independent statement of the candidate relation.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch

import crossdepth_ops as cdo
from crossdepth_ops import rigs

HEADS = 8
HEAD_DIM = 48
CONFIG_NAMES = ("paper", "2x", "4x", "1M", "paper_b4")
DTYPES = {
    "fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16, "fp64": torch.float64,
}
# The report's rigs are turned by this yaw: it puts the theta = +-pi seam of the grid inside
# the overlap of two cameras, so that candidate pairs cross the seam and the exactness check
# sees the angular wrap (the unturned rig has the seam inside the back camera alone).
SEAM_YAW_DEG = 45.0


def parse_config(name: str) -> tuple[str, int]:
    """``"paper"`` -> ("paper", 1); ``"paper_b4"`` -> ("paper", 4): a rig size of
    ``rigs.CONFIGS`` and a number of frames."""
    base, sep, frames = name.partition("_b")
    if base not in rigs.CONFIGS or (sep and not frames.isdigit()) or (sep and int(frames) < 1):
        raise ValueError(
            f"config: expected one of {sorted(rigs.CONFIGS)} optionally followed by _b<frames> "
            f"(e.g. paper_b4), got {name!r}"
        )
    return base, int(frames) if sep else 1


def config_size(config: str) -> int:
    """Tokens per camera of ``config`` times its frames: the order of sizes the report runs
    its configs in."""
    base, frames = parse_config(config)
    hp, wp = rigs.CONFIGS[base]
    return hp * wp * frames


def parse_dtype(name: str) -> torch.dtype:
    """``"bf16"`` -> torch.bfloat16 etc. (keys of ``DTYPES``)."""
    if name not in DTYPES:
        raise ValueError(f"dtype: expected one of {sorted(DTYPES)}, got {name!r}")
    return DTYPES[name]


def dtype_name(dtype: torch.dtype) -> str:
    """torch.bfloat16 -> "bf16" etc. (the inverse of ``parse_dtype``)."""
    return next(k for k, v in DTYPES.items() if v == dtype)


@dataclass
class WindowStats:
    """Size of the attention problem of a grid (docs/spec.md section 5 asks for these next to
    every timing). ``mean_candidates`` averages over all T tokens, valid or not."""

    n_tokens: int
    n_valid: int
    pairs: int
    mean_candidates: float
    max_candidates: int
    k_max: int
    frac_empty: float

    def as_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


@dataclass
class BenchInputs:
    """One benchmark problem.

    points (T, 3) float32, image_id / frame_id (T,) int64: packed rig tokens (frame-major);
    grid: the CylinderGrid every method uses; q, k, v, grad_out (T, H, C) ``dtype``, seeded
    standard normal; counts (T,) int64 candidates per token.
    """

    config: str
    n_frames: int
    device: torch.device
    dtype: torch.dtype
    points: torch.Tensor
    image_id: torch.Tensor
    frame_id: torch.Tensor
    grid: Any
    q: torch.Tensor
    k: torch.Tensor
    v: torch.Tensor
    grad_out: torch.Tensor
    counts: torch.Tensor
    stats: WindowStats
    yaw_offset_deg: float = 0.0
    cache: dict[str, Any] = field(default_factory=dict)

    @property
    def n_tokens(self) -> int:
        return self.q.shape[0]

    @property
    def scale(self) -> float:
        return self.q.shape[-1] ** -0.5


def make_inputs(
    config: str,
    device: torch.device | str,
    dtype: torch.dtype,
    *,
    heads: int = HEADS,
    head_dim: int = HEAD_DIM,
    seed: int = 0,
    grid_backend: str = "auto",
    yaw_offset_deg: float = 0.0,
) -> BenchInputs:
    """Build the rig of ``config`` (e.g. "paper", "paper_b4"), its grid and random q, k, v.

    The rig comes from ``crossdepth_ops.rigs.make_rig`` (turned by ``yaw_offset_deg``) with
    the docs/spec.md defaults (n_theta=360, n_h=128, window=5). q, k, v and grad_out are drawn
    on the device from a generator seeded with ``seed``, so every method and every run sees
    the same values.
    """
    device = torch.device(device)
    base, n_frames = parse_config(config)
    rig = rigs.make_rig(base, n_frames=n_frames, seed=seed, yaw_offset_deg=yaw_offset_deg)
    points, image_id, frame_id = (x.to(device) for x in rig.packed())
    grid = cdo.build_grid(
        points, image_id, frame_id=frame_id, n_frames=n_frames, backend=grid_backend
    )
    t = points.shape[0]
    gen = torch.Generator(device=device).manual_seed(seed)
    shape = (t, heads, head_dim)
    q, k, v, grad_out = (
        torch.randn(shape, generator=gen, device=device, dtype=torch.float32).to(dtype)
        for _ in range(4)
    )
    counts = candidate_counts(grid)
    return BenchInputs(
        config=config, n_frames=n_frames, device=device, dtype=dtype, points=points,
        image_id=image_id, frame_id=frame_id, grid=grid, q=q, k=k, v=v, grad_out=grad_out,
        counts=counts, stats=window_stats(grid, counts), yaw_offset_deg=yaw_offset_deg,
    )


# --------------------------------------------------------------------------- window geometry


def radius(grid: Any) -> int:
    """r of the grid's window K_W = 2r + 1."""
    return (grid.window - 1) // 2


def cell_coords(cell: torch.Tensor, n_theta: int, n_h: int) -> tuple[torch.Tensor, ...]:
    """cell (...,) int64 >= 0 -> frame f, row v, column u (each (...,) int64)."""
    return cell // (n_h * n_theta), (cell // n_theta) % n_h, cell % n_theta


def window_columns(n_theta: int, r: int) -> list[int]:
    """The column offsets of a window, d in [-r, r], each column of the cylinder once: where
    the window is wider than the grid (2r + 1 > n_theta) offsets that land on the same column
    modulo n_theta count once (docs/spec.md section 3, de-duplication)."""
    first: dict[int, int] = {}
    for d in range(-r, r + 1):
        first.setdefault(d % n_theta, d)
    return sorted(first.values())


def window_cells(grid: Any) -> torch.Tensor:
    """(T, K_W * n_d) int64: the distinct window cells of each token (rows v - r .. v + r of
    its frame, the columns of ``window_columns`` around u, wrapping in theta), -1 for rows
    past the grid edge and for invalid tokens. The order inside a row is not the canonical
    candidate order: this is for counting."""
    r, nt, nh = radius(grid), grid.n_theta, grid.n_h
    cell = grid.cell
    device = cell.device
    f, v, u = cell_coords(cell.clamp_min(0), nt, nh)
    dv = torch.arange(-r, r + 1, device=device)
    du = torch.tensor(window_columns(nt, r), dtype=torch.int64, device=device)
    rows = v[:, None, None] + dv[None, :, None]  # (T, K_W, 1)
    cols = (u[:, None, None] + du[None, None, :]) % nt  # (T, 1, n_d)
    cells = (f[:, None, None] * nh + rows) * nt + cols
    ok = (cell >= 0)[:, None, None] & (rows >= 0) & (rows < nh)
    return torch.where(ok, cells, -1).reshape(cell.shape[0], -1)


def candidate_counts(grid: Any) -> torch.Tensor:
    """(T,) int64: the number of candidates of each token (docs/spec.md section 3), counted
    from the cell occupancies without building the neighbour lists (which at 1M tokens would
    be billions of entries)."""
    cell, image = grid.cell, grid.image_id
    ok = cell >= 0
    n_images = int(image.max()) + 1 if image.numel() else 1
    per_cell = grid.offsets.diff()
    wc = window_cells(grid)
    inside = wc >= 0
    wcc = wc.clamp_min(0)
    total = torch.where(inside, per_cell[wcc], 0).sum(1)
    if grid.exclude_same_image:
        # Subtract the query's own image in each window cell: occupancy per (cell, image).
        key = torch.where(ok, cell * n_images + image, 0)
        per_cell_image = torch.zeros(per_cell.numel() * n_images, dtype=torch.int64,
                                     device=cell.device)
        per_cell_image.index_add_(0, key, ok.to(torch.int64))
        same = per_cell_image[wcc * n_images + image[:, None]]
        total = total - torch.where(inside, same, 0).sum(1)
    return total


def window_stats(grid: Any, counts: torch.Tensor | None = None) -> WindowStats:
    """Pairs, mean/max candidates per token, K_max and the fraction of tokens without any
    candidate (host reads; benchmarks only)."""
    counts = candidate_counts(grid) if counts is None else counts
    t = counts.numel()
    pairs = int(counts.sum())
    return WindowStats(
        n_tokens=t,
        n_valid=int((grid.cell >= 0).sum()),
        pairs=pairs,
        mean_candidates=pairs / max(t, 1),
        max_candidates=int(counts.max()) if t else 0,
        k_max=int(grid.max_occupancy),
        frac_empty=float((counts == 0).double().mean()) if t else 0.0,
    )


@dataclass
class WindowTables:
    """Per-token quantities the exact window rule compares, (T,) each, in some token order.

    row: frame and grid row folded into one int32, f * (n_h + 2r + 1) + v; the gap of 2r + 1
    between frames makes |row_a - row_b| <= r imply "same frame", so the rule needs no frame
    comparison. u: grid column (int32). image: image id (int32). valid: cell >= 0.
    """

    row: torch.Tensor
    u: torch.Tensor
    image: torch.Tensor
    valid: torch.Tensor


def window_tables(grid: Any, index: torch.Tensor | None = None) -> WindowTables:
    """Tables of the tokens ``index`` (default: all tokens in token order). Entries of
    ``index`` equal to -1 are padding: invalid."""
    r = radius(grid)
    if index is None:
        cell, image = grid.cell, grid.image_id
    else:
        cell = torch.where(index >= 0, grid.cell[index.clamp_min(0)], -1)
        image = grid.image_id[index.clamp_min(0)]
    f, v, u = cell_coords(cell.clamp_min(0), grid.n_theta, grid.n_h)
    return WindowTables(
        row=(f * (grid.n_h + 2 * r + 1) + v).to(torch.int32),
        u=u.to(torch.int32),
        image=image.to(torch.int32),
        valid=cell >= 0,
    )


def window_rule(
    tab: WindowTables, qi: torch.Tensor, ki: torch.Tensor, r: int, n_theta: int,
    exclude_same_image: bool,
) -> torch.Tensor:
    """Bool tensor (broadcast of qi, ki): is token ``ki`` a candidate of query ``qi``?
    docs/spec.md section 3 as a pairwise rule: both valid, same frame, |dv| <= r, circular
    |du| <= r, and different images when ``exclude_same_image``. Used as FlexAttention's
    mask_mod, to build the dense boolean mask and by the exactness check's reference."""
    du = (tab.u[qi] - tab.u[ki]).abs()
    keep = tab.valid[qi] & tab.valid[ki]
    keep = keep & ((tab.row[qi] - tab.row[ki]).abs() <= r)
    keep = keep & (torch.minimum(du, n_theta - du) <= r)
    if exclude_same_image:
        keep = keep & (tab.image[qi] != tab.image[ki])
    return keep


def frame_blocks(inp: BenchInputs) -> int:
    """Number of equal, contiguous frame blocks of the packed tokens (the rigs pack frame-major
    with the same token count per frame); 1 when the tokens are not laid out that way."""
    t, nf = inp.n_tokens, inp.n_frames
    if nf <= 1 or t % nf:
        return 1
    expected = torch.arange(t, device=inp.device) // (t // nf)
    return nf if bool((inp.frame_id == expected).all()) else 1
