"""Test helpers: grids from hand-picked cells and oracles that share no code with a backend.

The oracles are plain Python (or float64 torch on explicit lists), straight from the
definitions of docs/spec.md sections 3 and 4:

- ``brute_candidates`` loops over every token pair (small T only);
- ``window_oracle`` visits each token's window cell by cell through a dict of cells, fast
  enough for the 2x rigs (it is itself checked against ``brute_candidates``);
- ``dense_attention`` / ``dense_reference`` attend in float64 under a dense (T, T) pair
  mask, ``list_attention`` under explicit candidate lists (large T).
- ``eager_padded_attention`` is PyTorch's own eager attention in the inputs' dtype over
  padded candidate lists, the low-precision baseline (not an oracle).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

import crossdepth_ops as cdo
from crossdepth_ops.grid import CylinderGrid
from crossdepth_ops.models import CrossDepthNet, VisionTransformer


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


def window_oracle(
    cell: list[int] | Tensor,
    image_id: list[int] | Tensor,
    *,
    n_theta: int,
    n_h: int,
    window: int,
    exclude_same_image: bool = True,
) -> list[list[int]]:
    """Candidates of every token in canonical order, cell by cell from the definition.

    A dict maps each cell to its tokens in ascending token index (the sorted order within a
    cell); each query visits rows v - r..v + r on the grid, then d = -r..r, skipping a column
    it has already visited. Needs no grid, bucket order or backend.

    Args:
        cell: (T,) cells (f * n_h + v) * n_theta + u, -1 for invalid tokens.
        image_id: (T,) camera of each token.

    Returns:
        T lists of token indices.
    """
    cell = [int(c) for c in (cell.tolist() if isinstance(cell, Tensor) else cell)]
    img = [int(i) for i in (image_id.tolist() if isinstance(image_id, Tensor) else image_id)]
    r = (window - 1) // 2
    members: dict[int, list[int]] = {}
    for t, c in enumerate(cell):
        if c >= 0:
            members.setdefault(c, []).append(t)
    result = []
    for t, c in enumerate(cell):
        found: list[int] = []
        if c >= 0:
            f, v, u = c // (n_h * n_theta), (c // n_theta) % n_h, c % n_theta
            for row in range(max(0, v - r), min(n_h - 1, v + r) + 1):
                seen: set[int] = set()
                for d in range(-r, r + 1):
                    col = (u + d) % n_theta
                    if col in seen:
                        continue
                    seen.add(col)
                    for s in members.get((f * n_h + row) * n_theta + col, ()):
                        if not (exclude_same_image and img[s] == img[t]):
                            found.append(s)
        result.append(found)
    return result


def grid_oracle(grid: CylinderGrid) -> list[list[int]]:
    """``window_oracle`` on a grid's cells, images and settings."""
    return window_oracle(
        grid.cell,
        grid.image_id,
        n_theta=grid.n_theta,
        n_h=grid.n_h,
        window=grid.window,
        exclude_same_image=grid.exclude_same_image,
    )


def seam_crossing_pairs(grid: CylinderGrid) -> int:
    """Number of (query, candidate) pairs whose window offset crosses theta = +-pi.

    Both tokens of such a pair lie within r columns of the seam, so the oracle runs on those
    tokens alone (cheap at 4x): a pair crosses when its columns differ by more than r.
    Meaningful for n_theta > 2r (narrower grids wrap everywhere).
    """
    r = (grid.window - 1) // 2
    u = grid.cell % grid.n_theta
    band = torch.nonzero((grid.cell >= 0) & ((u < r) | (u >= grid.n_theta - r)))[:, 0]
    lists = window_oracle(
        grid.cell[band],
        grid.image_id[band],
        n_theta=grid.n_theta,
        n_h=grid.n_h,
        window=grid.window,
        exclude_same_image=grid.exclude_same_image,
    )
    cols = u[band].tolist()
    return sum(abs(cols[t] - cols[s]) > r for t, cands in enumerate(lists) for s in cands)


def candidate_mask(lists: list[list[int]]) -> Tensor:
    """(T, T) bool pair mask of candidate lists: mask[t, s] when s is a candidate of t."""
    n = len(lists)
    mask = torch.zeros(n, n, dtype=torch.bool)
    for t, cands in enumerate(lists):
        mask[t, cands] = True
    return mask


def dense_attention(
    q: Tensor, k: Tensor, v: Tensor, mask: Tensor, scale: float | None = None
) -> tuple[Tensor, Tensor]:
    """Float64 attention under a dense pair mask, differentiable in q, k and v.

    Args:
        q, k, v: (T, H, C); mask: (T, T) bool, mask[t, s] when s is a candidate of t.

    Returns:
        out (T, H, C) float64 (0 for queries without candidates) and lse (T, H) float64
        (-inf there).
    """
    scale = q.shape[-1] ** -0.5 if scale is None else scale
    qd, kd, vd = (x.double().cpu() for x in (q, k, v))
    s = torch.einsum("thc,shc->hts", qd, kd) * scale
    s = s.masked_fill(~mask, -math.inf)
    lse = torch.logsumexp(s, dim=-1)  # (H, T)
    p = torch.exp(s - torch.where(torch.isfinite(lse), lse, 0.0)[..., None])
    p = torch.where(mask, p, 0.0)
    out = torch.einsum("hts,shc->thc", p, vd)
    return out, lse.T.contiguous()


def dense_reference(
    q: Tensor, k: Tensor, v: Tensor, grid: CylinderGrid, scale: float | None = None
) -> tuple[Tensor, Tensor]:
    """Float64 attention with a dense (T, T) mask from brute_candidates (small T only)."""
    mask = candidate_mask(brute_candidates(grid))
    return dense_attention(q.detach(), k.detach(), v.detach(), mask, scale)


def list_attention(
    q: Tensor, k: Tensor, v: Tensor, lists: list[list[int]], scale: float | None = None
) -> tuple[Tensor, Tensor]:
    """Float64 attention over explicit candidate lists (e.g. ``window_oracle``'s), padded to
    the longest list; differentiable in q, k and v, for T too large for a dense mask.

    Args:
        q, k, v: (T, H, C); lists: T lists of candidate token indices.

    Returns:
        out (T, H, C) and lse (T, H) float64, as ``dense_attention``.
    """
    n = len(lists)
    scale = q.shape[-1] ** -0.5 if scale is None else scale
    width = max((len(c) for c in lists), default=0)
    index = torch.zeros(n, width, dtype=torch.int64)
    mask = torch.zeros(n, width, dtype=torch.bool)
    for t, cands in enumerate(lists):
        index[t, : len(cands)] = torch.tensor(cands, dtype=torch.int64)
        mask[t, : len(cands)] = True
    qd, kd, vd = (x.double().cpu() for x in (q, k, v))
    s = torch.einsum("thc,tmhc->thm", qd, kd[index]) * scale
    s = s.masked_fill(~mask[:, None, :], -math.inf)
    lse = torch.logsumexp(s, dim=-1)  # (T, H)
    finite = torch.isfinite(lse)
    p = torch.where(mask[:, None, :], torch.exp(s - torch.where(finite, lse, 0.0)[..., None]), 0.0)
    out = torch.einsum("thm,tmhc->thc", p, vd[index])
    return out, lse


def eager_padded_attention(
    q: Tensor,
    k: Tensor,
    v: Tensor,
    go: Tensor,
    nbr_off: Tensor,
    nbr_idx: Tensor,
    scale: float,
    gather_elements: int = 1 << 29,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """PyTorch's own eager attention in q's dtype over padded candidate lists: the
    low-precision baseline docs/spec.md (section 4) measures kernels against.

    Args:
        q, k, v, go: (T, H, C) one dtype (go the gradient of out); nbr_off (T + 1,), nbr_idx
            (nnz,) int64: the candidate lists in CSR, as ``window_neighbors`` gives them.

    Returns:
        (out, dq, dk, dv), (T, H, C) q.dtype. Queries go in chunks whose padded (rows, M, H, C)
        gather holds at most ``gather_elements`` values. The chunks' dk and dv are summed in
        float32 (float64 for float64) and rounded once at the end: for one chunk that is
        exactly one eager call; for several, where one eager call would accumulate them in
        q's dtype, a baseline no looser.
    """
    count = nbr_off[1:] - nbr_off[:-1]
    n, h, c = q.shape
    m = max(int(count.max()), 1) if n else 1
    rows = max(1, gather_elements // (m * h * c))
    slot = torch.arange(m, device=q.device)
    k, v = (x.detach().requires_grad_(True) for x in (k, v))
    out, dq = torch.empty_like(q), torch.empty_like(q)
    dk = torch.zeros(q.shape, dtype=torch.promote_types(q.dtype, torch.float32), device=q.device)
    dv = torch.zeros_like(dk)
    for lo in range(0, n, rows):
        hi = min(n, lo + rows)
        mask = slot[None, :] < count[lo:hi, None]
        idx = torch.where(mask, nbr_off[lo:hi, None] + slot[None, :], 0)
        idx = nbr_idx[idx.clamp(max=max(nbr_idx.numel() - 1, 0))] if nbr_idx.numel() else idx
        qc = q.detach()[lo:hi].requires_grad_(True)
        s = torch.einsum("thc,tmhc->thm", qc, k[idx]) * scale
        s = s.masked_fill(~mask[:, None, :], -math.inf)
        p = torch.softmax(s, dim=-1).nan_to_num(0.0)
        oc = torch.einsum("thm,tmhc->thc", p, v[idx])
        gq, gk, gv = torch.autograd.grad(oc, (qc, k, v), go[lo:hi])
        out[lo:hi], dq[lo:hi] = oc.detach(), gq
        dk += gk.to(dk.dtype)
        dv += gv.to(dv.dtype)
    return out, dq, dk.to(q.dtype), dv.to(q.dtype)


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
    """A small random problem with odd grid shapes, all inside docs/spec.md's domain: 0 to 300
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


#: The shape families the fast backends are tested on, at sizes a Python oracle handles:
#: id -> (tokens, n_theta, n_h, window, n_frames). Windows 7-31, one column, one row, several
#: frames, rows clipped at both ends, and grids no wider than the window (n_theta <= 2r,
#: where each cell is visited once).
SHAPE_FAMILIES: dict[str, tuple[int, int, int, int, int]] = {
    "w7": (300, 16, 6, 7, 1),
    "w7-2frames": (300, 9, 2, 7, 2),
    "w21-clipped-rows": (300, 48, 12, 21, 1),
    "w31": (400, 64, 32, 31, 1),
    "w31-narrow": (300, 20, 40, 31, 1),
    "w1": (200, 5, 2, 1, 1),
    "n_theta1": (200, 1, 3, 3, 1),
    "n_theta1-n_h1": (150, 1, 1, 5, 1),
    "n_h1": (250, 9, 1, 3, 1),
    "n_theta3-w5": (200, 3, 2, 5, 1),
    "n_theta2-3frames": (150, 2, 1, 3, 3),
    "3frames": (300, 13, 3, 3, 3),
}


def dense_cell_grid(
    n: int,
    n_theta: int,
    n_h: int,
    window: int,
    n_frames: int,
    *,
    seed: int,
    n_images: int = 3,
    exclude_same_image: bool = True,
    backend: str = "torch",
) -> CylinderGrid:
    """A grid of random cells over every frame, about 5% of the tokens invalid."""
    g = torch.Generator().manual_seed(seed)
    cell = torch.randint(0, n_frames * n_theta * n_h, (n,), generator=g)
    cell[torch.rand(n, generator=g) < 0.05] = -1
    image_id = torch.randint(0, n_images, (n,), generator=g)
    return grid_from_cells(
        cell,
        image_id,
        n_theta=n_theta,
        n_h=n_h,
        window=window,
        n_frames=n_frames,
        exclude_same_image=exclude_same_image,
        backend=backend,
    )


def lists_to_csr(lists: list[list[int]]) -> tuple[Tensor, Tensor]:
    """Candidate lists -> (nbr_offsets (T + 1,), nbr_index (nnz,)) int64, as window_neighbors."""
    counts = torch.tensor([len(c) for c in lists], dtype=torch.int64)
    offsets = torch.zeros(len(lists) + 1, dtype=torch.int64)
    offsets[1:] = torch.cumsum(counts, 0)
    index = torch.tensor([s for c in lists for s in c], dtype=torch.int64)
    return offsets, index


def shape_family_grid(family: str, *, exclude_same_image: bool, backend: str) -> CylinderGrid:
    """The random-cell grid of ``SHAPE_FAMILIES[family]`` (seeded by its size), as the
    shape-family tests of every op build it."""
    n, n_theta, n_h, window, n_frames = SHAPE_FAMILIES[family]
    return dense_cell_grid(n, n_theta, n_h, window, n_frames, seed=n + window,
                           exclude_same_image=exclude_same_image, backend=backend)


def tiny_crossdepth_net(*, patch_size: int = 16, lora_rank: int = 0,
                        **kwargs: object) -> CrossDepthNet:
    """A CrossDepthNet small enough for CPU tests: a 2-block, 32-wide ViT, a 36 x 8 cylinder
    grid and a narrow decoder, on the torch backend (``kwargs`` go to CrossDepthNet)."""
    encoder = VisionTransformer(img_size=64, patch_size=patch_size, embed_dim=32, depth=2,
                                num_heads=2, lora_rank=lora_rank)
    return CrossDepthNet(encoder, max_depth=80.0, n_theta=36, n_h=8, num_freqs=4,
                         backend="torch", num_heads=4, decoder_features=16,
                         decoder_channels=(8, 16, 16, 32), **kwargs)
