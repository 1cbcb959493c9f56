"""crossdepth_ops.rigs: shapes, determinism, scene sanity and cross-camera overlap."""

from __future__ import annotations

import math

import pytest
import torch

from crossdepth_ops.geometry import camera_rays, lift_depth, rig_origin, token_intrinsics
from crossdepth_ops.rigs import CONFIGS, LAYOUTS, SyntheticRig, make_rig

from .helpers import seam_crossing_pairs

LAYOUT_NAMES = sorted(LAYOUTS)


@pytest.mark.parametrize("layout", LAYOUT_NAMES)
@pytest.mark.parametrize(("config", "n_frames"), [("paper", 1), ("paper", 3), ("2x", 2)])
def test_shapes_and_dtypes(config: str, n_frames: int, layout: str) -> None:
    rig = make_rig(config, n_frames, layout, seed=1)
    hp, wp = CONFIGS[config]
    b, n = n_frames, 6
    assert rig.points.shape == (b, n, hp, wp, 3)
    assert rig.depth.shape == (b, n, hp, wp)
    assert rig.intrinsics.shape == (b, n, 3, 3)
    assert rig.cam_to_ego.shape == (b, n, 4, 4)
    for t in (rig.points, rig.depth, rig.intrinsics, rig.cam_to_ego):
        assert t.dtype == torch.float32 and t.device.type == "cpu" and t.is_contiguous()
    assert rig.image_size == (hp * 16, wp * 16)
    assert (rig.patch, rig.layout, rig.config) == (16, layout, config)
    assert (rig.n_frames, rig.n_cameras, rig.n_tokens) == (b, n, b * n * hp * wp)


def test_1m_config_builds_a_full_scene() -> None:
    rig = make_rig("1M", 1)
    assert rig.points.shape == (1, 6, 320, 544, 3)
    assert rig.packed()[0].shape == (1_044_480, 3)
    assert torch.isfinite(rig.points).all()
    assert (rig.depth > 0).all() and (rig.depth <= 80.0).all()
    # The same scene as the paper size, sampled finer: ground, boxes and wall in every camera.
    ego = rig.points + rig_origin(rig.cam_to_ego)[:, None, None, None, :]
    ground = (ego[..., 2].abs() < 1e-3).flatten(2).float().mean(-1)  # (1, N)
    assert (ground > 0.02).all(), ground
    assert ((ego[..., 2] > 1.0) & (ego[..., :2].norm(dim=-1) < 30.0)).flatten(2).any(-1).all()


def test_patch_keyword_sets_image_size_and_intrinsics() -> None:
    a, b = make_rig("paper", patch=16), make_rig("paper", patch=8)
    assert b.image_size == (192, 320)
    # Same FOV, half the pixels: the token-grid geometry (hence depth) is unchanged.
    torch.testing.assert_close(b.intrinsics[..., :2, :], a.intrinsics[..., :2, :] / 2)
    torch.testing.assert_close(b.depth, a.depth)


def test_deterministic_by_seed() -> None:
    a, b = make_rig("paper", 2, seed=7), make_rig("paper", 2, seed=7)
    for name in ("points", "depth", "intrinsics", "cam_to_ego"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name
    c = make_rig("paper", 2, seed=8)
    assert not torch.equal(a.depth, c.depth)
    # Frames of one batch are different scenes of the same rig ...
    assert not torch.equal(a.depth[0], a.depth[1])
    assert torch.equal(a.cam_to_ego[0], a.cam_to_ego[1])
    # ... and frame b does not depend on how many frames follow it.
    assert torch.equal(make_rig("paper", 1, seed=7).depth[0], a.depth[0])


@pytest.mark.parametrize("layout", LAYOUT_NAMES)
def test_depth_range_and_scene(layout: str) -> None:
    rig = make_rig("2x", 3, layout, seed=0)
    assert torch.isfinite(rig.depth).all() and torch.isfinite(rig.points).all()
    assert (rig.depth > 0).all() and (rig.depth <= 80.0).all()
    ego = rig.points + rig_origin(rig.cam_to_ego)[:, None, None, None, :]
    # Nothing lies below the ground plane, and the ground is visible in every camera.
    assert ego[..., 2].min() > -1e-3
    ground = (ego[..., 2].abs() < 1e-3).flatten(2).float().mean(-1)  # (B, N)
    assert (ground > 0.02).all(), ground
    assert 0.1 < ground.mean() < 0.6, ground.mean()
    # Everything lies within the enclosing wall (<= 60 m radius, centre within 3 m * sqrt 2).
    assert ego[..., :2].norm(dim=-1).max() < 65.0
    # Boxes make the scene non-trivial: some surface above 1 m and closer than 30 m.
    close_and_high = (ego[..., 2] > 1.0) & (ego[..., :2].norm(dim=-1) < 30.0)
    assert close_and_high.flatten(1).any(-1).all()


def test_points_are_lifted_depth() -> None:
    rig = make_rig("paper", 2, "nuscenes", seed=3)
    expected = lift_depth(rig.depth, rig.intrinsics, rig.cam_to_ego, rig.patch)
    torch.testing.assert_close(rig.points, expected)
    # The origin is the centroid of the camera centres, about 1.5 m above the ground.
    origin = rig_origin(rig.cam_to_ego)
    assert origin[:, :2].norm(dim=-1).max() < 0.5
    assert ((origin[:, 2] - 1.5).abs() < 0.1).all()


@pytest.mark.parametrize("layout", LAYOUT_NAMES)
def test_rig_geometry_matches_spec(layout: str) -> None:
    rig = make_rig("paper", 1, layout)
    c2e = rig.cam_to_ego[0].double()
    rot = c2e[:, :3, :3]
    torch.testing.assert_close(
        rot @ rot.transpose(1, 2), torch.eye(3, dtype=torch.float64).expand(6, 3, 3)
    )
    assert torch.allclose(torch.linalg.det(rot), torch.ones(6, dtype=torch.float64))
    forward = rot[:, :, 2]  # optical axis in the ego frame
    yaw = torch.rad2deg(torch.atan2(forward[:, 1], forward[:, 0]))
    torch.testing.assert_close(
        yaw,
        torch.tensor([0.0, 55.0, 110.0, 180.0, -110.0, -55.0], dtype=torch.float64),
        atol=1e-4,
        rtol=0,
    )
    # Looking slightly down, image x pointing right (ego: clockwise from the optical axis).
    assert ((forward[:, 2] < 0) & (forward[:, 2] > -0.1)).all()
    right = rot[:, :, 0]
    assert (torch.linalg.cross(forward, right)[:, 2] < 0).all()
    centre = c2e[:, :3, 3]
    assert ((centre[:, :2].norm(dim=-1) - 1.0).abs() < 0.5).all()
    assert ((centre[:, 2] - 1.5).abs() < 0.15).all()
    # Horizontal FOV from fx: about 70 degrees, the back camera about 110.
    fx = rig.intrinsics[0, :, 0, 0].double()
    hfov = torch.rad2deg(2 * torch.atan(rig.image_size[1] / 2 / fx))
    assert ((hfov[[0, 1, 2, 4, 5]] - 70).abs() < 8).all()
    assert (hfov[3] - 110).abs() < 5


def test_layouts_differ() -> None:
    a, b = make_rig("paper", layout="ddad"), make_rig("paper", layout="nuscenes")
    assert not torch.allclose(a.intrinsics, b.intrinsics)
    assert not torch.allclose(a.cam_to_ego, b.cam_to_ego)
    assert not torch.allclose(a.depth, b.depth)
    assert a.image_size == b.image_size


def _visible_fraction(rig: SyntheticRig, src: int, dst: int) -> float:
    """Fraction of camera src's token points that land in camera dst's image in front of it."""
    ego = rig.points[0, src].reshape(-1, 3).double() + rig_origin(rig.cam_to_ego[0].double())
    ego_to_cam = torch.linalg.inv(rig.cam_to_ego[0, dst].double())
    cam = ego @ ego_to_cam[:3, :3].T + ego_to_cam[:3, 3]
    pix = cam @ rig.intrinsics[0, dst].double().T
    z = cam[:, 2]
    u, v = pix[:, 0] / z, pix[:, 1] / z
    h, w = rig.image_size
    inside = (z > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    return inside.double().mean().item()


@pytest.mark.parametrize("layout", LAYOUT_NAMES)
def test_adjacent_cameras_overlap(layout: str) -> None:
    rig = make_rig("2x", 1, layout, seed=2)
    for n in range(6):
        for m in ((n + 1) % 6, (n - 1) % 6):
            frac = _visible_fraction(rig, n, m)
            assert 0.05 < frac < 0.6, (n, m, frac)
    # Opposite cameras (front and back) share nothing.
    assert _visible_fraction(rig, 0, 3) == 0.0
    assert _visible_fraction(rig, 3, 0) == 0.0


def test_overlap_sees_the_same_surface() -> None:
    # A point of camera 0 that camera 1 sees must be near camera 1's own depth there: the
    # cameras look at one scene, not at independent depth maps.
    rig = make_rig("4x", 1, "ddad", seed=4)
    ego = rig.points[0, 0].reshape(-1, 3).double() + rig_origin(rig.cam_to_ego[0].double())
    ego_to_cam = torch.linalg.inv(rig.cam_to_ego[0, 1].double())
    cam = ego @ ego_to_cam[:3, :3].T + ego_to_cam[:3, 3]
    tok = cam @ token_intrinsics(rig.intrinsics[0, 1].double(), rig.patch).T
    j = (tok[:, 0] / tok[:, 2]).round().long()
    i = (tok[:, 1] / tok[:, 2]).round().long()
    hp, wp = rig.depth.shape[-2:]
    seen = (cam[:, 2] > 0) & (i >= 0) & (i < hp) & (j >= 0) & (j < wp)
    assert seen.sum() > 100
    other = rig.depth[0, 1][i[seen], j[seen]].double()
    rel = (other - cam[seen, 2]).abs() / cam[seen, 2]
    assert rel.median() < 0.05, rel.median()


def test_packed_order_and_ids() -> None:
    rig = make_rig("paper", 2, seed=5)
    points, image_id, frame_id = rig.packed()
    b, n, hp, wp = rig.depth.shape
    t = b * n * hp * wp
    assert points.shape == (t, 3) and image_id.shape == (t,) and frame_id.shape == (t,)
    assert image_id.dtype == torch.int64 and frame_id.dtype == torch.int64
    for bb, nn, ii, jj in [
        (0, 0, 0, 0),
        (0, 0, 0, 1),
        (0, 0, 1, 0),
        (0, 1, 0, 0),
        (1, 0, 0, 0),
        (1, 5, 23, 39),
        (1, 2, 7, 11),
    ]:
        k = ((bb * n + nn) * hp + ii) * wp + jj
        assert torch.equal(points[k], rig.points[bb, nn, ii, jj])
        assert (image_id[k].item(), frame_id[k].item()) == (nn, bb)
    assert torch.equal(torch.bincount(image_id), torch.full((n,), b * hp * wp))
    assert torch.equal(torch.bincount(frame_id), torch.full((b,), n * hp * wp))
    # Ids are non-decreasing in the (b, n) major order.
    key = frame_id * n + image_id
    assert (key[1:] >= key[:-1]).all()


def test_to_device_copies() -> None:
    rig = make_rig("paper", 1)
    moved = rig.to("cpu")
    assert isinstance(moved, SyntheticRig)
    assert torch.equal(moved.points, rig.points) and moved.image_size == rig.image_size
    assert (moved.layout, moved.config, moved.patch) == (rig.layout, rig.config, rig.patch)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"config": "8x"}, "config"),
        ({"layout": "kitti"}, "layout"),
        ({"n_frames": 0}, "n_frames"),
        ({"seed": -1}, "seed"),
        ({"patch": 0}, "patch"),
        ({"max_depth": 0.0}, "max_depth"),
        ({"yaw_offset_deg": math.nan}, "yaw_offset_deg"),
        ({"yaw_offset_deg": "45"}, "yaw_offset_deg"),
    ],
)
def test_make_rig_rejects_bad_arguments(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        make_rig(**kwargs)


def test_paper_rig_candidate_statistics() -> None:
    """The paper-size rig has about 9.8k candidate pairs, and ~60% of its queries none."""
    import crossdepth_ops as cdo

    points, image_id, _ = make_rig("paper", 1, "ddad", seed=0).packed()
    grid = cdo.build_grid(points, image_id, backend="torch")
    nbr_offsets, _ = cdo.window_neighbors(grid, backend="torch")
    counts = nbr_offsets.diff()
    assert 5_000 < counts.sum().item() < 20_000
    assert 0.45 < (counts == 0).double().mean().item() < 0.75
    assert 2 <= grid.max_occupancy.item() <= 6


@pytest.mark.parametrize("layout", LAYOUT_NAMES)
def test_box_culling_is_exact(layout: str) -> None:
    # The footprint culling is an optimisation only: testing every box on every token of
    # every camera must give the same ray lengths, bit for bit.
    from crossdepth_ops import rigs

    cams = rigs.LAYOUTS[layout]
    hp, wp = CONFIGS["paper"]
    c2e = torch.stack([rigs._cam_to_ego(c) for c in cams.cameras])
    k = torch.stack([rigs._intrinsics(c, cams, hp * 16, wp * 16) for c in cams.cameras])
    scenes = [rigs._sample_scene(s) for s in range(6)]
    wall = torch.stack([w for w, _ in scenes]).float()
    boxes = torch.stack([b for _, b in scenes])
    culled = rigs._box_footprints(boxes, c2e, token_intrinsics(k, 16), hp, wp)
    everything = [
        (b, m, n, 0, hp, 0, wp) for b in range(6) for m in range(boxes.shape[1]) for n in range(6)
    ]
    assert len(culled) < len(everything) / 2
    rays = torch.einsum(
        "nij,nhwj->nhwi", c2e[:, :3, :3].float(), camera_rays(k.float(), hp, wp, 16)
    )
    origins = c2e[:, :3, 3].tolist()
    t_culled = rigs._ray_cast(origins, rays, wall, boxes.tolist(), culled)
    t_all = rigs._ray_cast(origins, rays, wall, boxes.tolist(), everything)
    assert torch.equal(t_culled, t_all)


@pytest.mark.parametrize("layout", LAYOUT_NAMES)
def test_yaw_offset_turns_the_whole_rig(layout: str) -> None:
    base = make_rig("paper", 2, layout, seed=3)
    turned = make_rig("paper", 2, layout, seed=3, yaw_offset_deg=45.0)
    assert (base.yaw_offset_deg, turned.yaw_offset_deg) == (0.0, 45.0)
    a = math.radians(45.0)
    turn = torch.tensor(
        [[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]],
        dtype=torch.float64,
    )
    # Every camera's orientation and centre turned by 45 degrees about z; the lenses unchanged.
    c2e, c2e_turned = base.cam_to_ego.double(), turned.cam_to_ego.double()
    torch.testing.assert_close(c2e_turned[..., :3, :3], turn @ c2e[..., :3, :3], atol=1e-6, rtol=0)
    torch.testing.assert_close(c2e_turned[..., :3, 3], c2e[..., :3, 3] @ turn.T, atol=1e-6, rtol=0)
    assert torch.equal(turned.intrinsics, base.intrinsics)
    forward = c2e_turned[0, :, :3, 2]
    yaw = torch.rad2deg(torch.atan2(forward[:, 1], forward[:, 0]))
    want = torch.tensor([45.0, 100.0, 155.0, -135.0, -65.0, -10.0], dtype=torch.float64)
    torch.testing.assert_close(yaw, want, atol=1e-4, rtol=0)
    # The scenes stay put, so the turned cameras see other surfaces; the points are still
    # the lifted depth, and a full turn gives back the default cameras.
    assert not torch.allclose(turned.depth, base.depth)
    expected = lift_depth(turned.depth, turned.intrinsics, turned.cam_to_ego, turned.patch)
    torch.testing.assert_close(turned.points, expected)
    full = make_rig("paper", 1, layout, seed=3, yaw_offset_deg=360.0)
    torch.testing.assert_close(full.cam_to_ego, base.cam_to_ego[:1], atol=1e-6, rtol=0)
    # 0 is the default rig, bit for bit.
    zero = make_rig("paper", 2, layout, seed=3, yaw_offset_deg=0.0)
    assert torch.equal(zero.points, base.points) and torch.equal(zero.cam_to_ego, base.cam_to_ego)


@pytest.mark.parametrize(("config", "at_least"), [("2x", 2_000), ("4x", 30_000)])
def test_yawed_rig_puts_the_seam_inside_an_overlap(config: str, at_least: int) -> None:
    """The default rigs have no candidate pair across theta = +-pi (only the back camera sees
    the seam, and same-image pairs are excluded); 45 degrees of yaw give thousands."""
    import crossdepth_ops as cdo

    counts = {}
    for offset in (0.0, 45.0):
        points, image_id, _ = make_rig(config, 1, "ddad", seed=0, yaw_offset_deg=offset).packed()
        grid = cdo.build_grid(points, image_id, backend="torch")
        counts[offset] = seam_crossing_pairs(grid)
    assert counts[0.0] == 0
    assert counts[45.0] >= at_least, counts
