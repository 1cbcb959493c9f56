"""Test helpers: grids from hand-picked cells and a brute-force statement of SPEC.md.

The brute-force functions loop over token pairs in Python, straight from the definitions
of SPEC.md section 3 and 4, sharing no code with any backend.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

import crossdepth_ops as cdo
from crossdepth_ops.grid import CylinderGrid


def grid_from_cells(
    cell: list[int] | Tensor,
    image_id: list[int] | Tensor,
    *,
    n_theta: int,
    n_h: int,
    window: int,
    n_frames: int = 1,
    exclude_same_image: bool = True,
    backend: str = "torch",
    device: str | torch.device = "cpu",
) -> CylinderGrid:
    """A CylinderGrid whose cells are given directly (bypassing the binning)."""
    cell = torch.as_tensor(cell, dtype=torch.int64, device=device)
    image_id = torch.as_tensor(image_id, dtype=torch.int64, device=device)
    n_cells = n_frames * n_h * n_theta
    order, offsets, kmax = cdo.bucket_sort(
        cell, n_cells, return_max_occupancy=True, backend=backend
    )
    plane = n_h * n_theta
    frame_id = torch.where(cell >= 0, cell // plane, 0)
    return CylinderGrid(
        cell=cell,
        image_id=image_id,
        frame_id=frame_id,
        order=order,
        offsets=offsets,
        max_occupancy=kmax,
        h_range=torch.zeros(n_frames, 2, device=device),
        n_theta=n_theta,
        n_h=n_h,
        window=window,
        n_frames=n_frames,
        exclude_same_image=exclude_same_image,
    )


def grid_args(grid: CylinderGrid) -> tuple:
    """The grid part of a kernel's arguments (docs/backends.md): cell, image_id, order,
    offsets, n_theta, n_h, window, exclude_same_image."""
    return (grid.cell, grid.image_id, grid.order, grid.offsets, grid.n_theta, grid.n_h,
            grid.window, grid.exclude_same_image)


def brute_candidates(grid: CylinderGrid) -> list[list[int]]:
    """Candidates of every token in canonical order, by looping over all pairs."""
    cell = grid.cell.tolist()
    img = grid.image_id.tolist()
    order = grid.order.tolist()
    sorted_pos = {t: p for p, t in enumerate(order)}
    n_theta, n_h = grid.n_theta, grid.n_h
    r = (grid.window - 1) // 2
    result = []
    for t, ct in enumerate(cell):
        if ct < 0:
            result.append([])
            continue
        ft, vt, ut = ct // (n_h * n_theta), (ct // n_theta) % n_h, ct % n_theta
        keyed = []
        for s, cs in enumerate(cell):
            if cs < 0 or (grid.exclude_same_image and img[s] == img[t]):
                continue
            fs, vs, us = cs // (n_h * n_theta), (cs // n_theta) % n_h, cs % n_theta
            if fs != ft or abs(vs - vt) > r:
                continue
            first_d = next((d for d in range(-r, r + 1) if (ut + d) % n_theta == us), None)
            if first_d is None:
                continue
            keyed.append(((vs, first_d, sorted_pos[s]), s))
        result.append([s for _, s in sorted(keyed)])
    return result


def dense_reference(
    q: Tensor, k: Tensor, v: Tensor, grid: CylinderGrid, scale: float | None = None
) -> tuple[Tensor, Tensor]:
    """Float64 attention with a dense (T, T) mask from brute_candidates (small T only)."""
    n = q.shape[0]
    scale = q.shape[-1] ** -0.5 if scale is None else scale
    mask = torch.zeros(n, n, dtype=torch.bool)
    for t, cands in enumerate(brute_candidates(grid)):
        mask[t, cands] = True
    qd, kd, vd = (x.detach().double().cpu() for x in (q, k, v))
    s = torch.einsum("thc,shc->hts", qd, kd) * scale
    s = s.masked_fill(~mask, -math.inf)
    lse = torch.logsumexp(s, dim=-1)  # (H, T)
    p = torch.exp(s - torch.where(torch.isfinite(lse), lse, 0.0)[..., None])
    p = torch.where(mask, p, 0.0)
    out = torch.einsum("hts,shc->thc", p, vd)
    return out, lse.T.contiguous()


def assert_rel_close(
    got: Tensor, ref: Tensor, tol: float, name: str, scale: Tensor | None = None
) -> None:
    """||got - ref|| <= tol * ||ref|| + 1e-12 (Frobenius, float64): the absolute slack covers a
    reference that is rounding noise around an exact zero (one candidate: zero gradient).
    With ``scale``: ||got - ref|| <= tol * max(||ref||, ||scale||), so results that cancel to
    about zero (a query with one candidate has dq = 0) are measured against the size of what
    they are made of (e.g. grad_out for the gradients)."""
    diff = (got.double().cpu() - ref.double().cpu()).norm().item()
    ref_norm = ref.double().norm().item()
    if scale is None:
        bound = tol * ref_norm + 1e-12
    else:
        bound = tol * max(ref_norm, scale.double().norm().item())
    assert diff <= bound, f"{name}: error {diff:.3g} > {bound:.3g}"


def rel_err(a: Tensor, b: Tensor) -> float:
    """Relative Frobenius error ||a - b|| / ||b|| in float64 (0 when both are 0)."""
    a, b = a.double().cpu(), b.double().cpu()
    denom = b.norm().item()
    diff = (a - b).norm().item()
    return diff / denom if denom > 0 else diff


def random_rig_grid(
    n_tokens: int,
    n_images: int,
    seed: int,
    *,
    n_theta: int = 24,
    n_h: int = 6,
    window: int = 5,
    n_frames: int = 1,
    backend: str = "torch",
    exclude_same_image: bool = True,
) -> CylinderGrid:
    """A small random rig: points around the origin, some invalid."""
    g = torch.Generator().manual_seed(seed)
    pts = torch.randn(n_tokens, 3, generator=g, dtype=torch.float64) * 5
    pts[::17] = float("nan")
    img = torch.randint(0, n_images, (n_tokens,), generator=g)
    frame = torch.randint(0, n_frames, (n_tokens,), generator=g)
    valid = torch.rand(n_tokens, generator=g) > 0.1
    return cdo.build_grid(
        pts,
        img,
        frame_id=frame,
        valid=valid,
        n_theta=n_theta,
        n_h=n_h,
        window=window,
        n_frames=n_frames,
        backend=backend,
        exclude_same_image=exclude_same_image,
    )


def random_small_problem(seed: int) -> dict:
    """A small random problem with odd grid shapes, all inside SPEC.md's domain: 0 to 300
    tokens, 1 to 360 columns (windows wider than the grid included), 1 to 128 rows, windows 1
    to 9, up to 3 frames, NaN/Inf/on-axis points, tokens masked by ``valid``, one or several
    images, and now and then a fixed h_range (n_frames, 2), as the kernel functions take it.
    Keys: the Warp tests' check_pipeline arguments (CPU tensors)."""
    g = torch.Generator().manual_seed(seed)

    def pick(options: list):
        return options[int(torch.randint(len(options), (1,), generator=g))]

    n = pick([0, 1, 2, 5, 17, 64, 300])
    points = torch.randn(n, 3, generator=g, dtype=torch.float64) * 10
    bad = torch.rand(n, generator=g) < pick([0.0, 0.2])
    points[bad, 0] = pick([math.nan, math.inf, 0.0])
    if pick([False, True]):
        points[bad, 1] = 0.0  # where x = 0 too: rho = 0
    n_frames = pick([1, 2, 3])
    fixed = pick([None, None, torch.tensor([[-0.5, 0.5]], dtype=torch.float64)])
    if fixed is not None:
        fixed = fixed.repeat(n_frames, 1)
    return {
        "points": points,
        "image_id": torch.randint(0, pick([1, 2, 6]), (n,), generator=g),
        "frame_id": torch.randint(0, n_frames, (n,), generator=g),
        "valid": torch.rand(n, generator=g) >= pick([0.0, 0.3]),
        "n_frames": n_frames,
        "n_theta": pick([1, 2, 3, 4, 7, 16, 360]),
        "n_h": pick([1, 2, 3, 8, 128]),
        "window": pick([1, 3, 5, 9]),
        "exclude_same_image": pick([True, False]),
        "n_heads": pick([1, 2]),
        "head_dim": pick([1, 3, 8]),
        "h_range": fixed,
    }
