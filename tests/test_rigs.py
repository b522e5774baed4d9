"""Random rigs look at their target within the asked ranges; placed hands lie fully inside >= k views."""

import math

import pytest
import torch

from torchhand import so3
from torchhand.errors import ShapeError, TorchhandError
from torchhand.hand.model import HandModel
from torchhand.observe.rigs import hand_points, place_in_view, random_rig, views_containing

TARGET = torch.tensor([0.05, -0.02, 0.3], dtype=torch.float64)


@pytest.fixture(scope="module")
def model64():
    return HandModel(dtype=torch.float64)


def _poses(model, n, seed=0):
    g = torch.Generator().manual_seed(seed)
    pose = model.random_pose(n, generator=g)
    pose[:, 3:6] = so3.log(so3.exp(math.pi * (2 * torch.rand(n, 3, generator=g, dtype=torch.float64) - 1)))
    return pose


def test_rig_looks_at_target_within_ranges():
    cams = random_rig(
        7,
        resolution=(240, 320),
        generator=torch.Generator().manual_seed(1),
        distance=(0.4, 0.5),
        elevation=(-10.0, 40.0),
        focal=(250.0, 300.0),
        principal_jitter=6.0,
        roll=15.0,
        target=TARGET,
        dtype=torch.float64,
    )
    assert cams.num_cameras == 7 and cams.image_size == (240, 320) and cams.dtype == torch.float64
    uv, depth = cams.project(TARGET[None])
    assert torch.allclose(uv[:, 0], cams.K[:, :2, 2], atol=1e-9)  # the target is on every optical axis
    dist = (cams.centers() - TARGET).norm(dim=-1)
    assert bool(((dist >= 0.4) & (dist <= 0.5)).all()) and torch.allclose(depth[:, 0], dist)
    offset = cams.centers() - TARGET
    elev = torch.rad2deg(torch.asin(offset[:, 2] / dist))
    assert bool(((elev >= -10 - 1e-9) & (elev <= 40 + 1e-9)).all())
    f = cams.K[:, 0, 0]
    assert bool(((f >= 250) & (f <= 300)).all()) and torch.equal(cams.K[:, 1, 1], f)
    centre = torch.tensor([(320 - 1) / 2, (240 - 1) / 2], dtype=torch.float64)
    assert bool(((cams.K[:, :2, 2] - centre).abs() <= 6.0).all())
    azimuth = torch.atan2(offset[:, 1], offset[:, 0]).sort().values
    gaps = torch.diff(torch.cat([azimuth, azimuth[:1] + 2 * math.pi]))
    assert gaps.max() < 2 * (2 * math.pi / 7) + 1e-9  # spread around the target: no gap of more than 2 slots


def test_rig_fov_roll_and_reproducibility():
    a = random_rig(5, generator=torch.Generator().manual_seed(3), fov=(50.0, 60.0))
    b = random_rig(5, generator=torch.Generator().manual_seed(3), fov=(50.0, 60.0))
    c = random_rig(5, generator=torch.Generator().manual_seed(4), fov=(50.0, 60.0))
    assert torch.equal(a.K, b.K) and torch.equal(a.T_cam_world, b.T_cam_world)
    assert not torch.equal(a.T_cam_world, c.T_cam_world)
    fov = torch.rad2deg(2 * torch.atan((256 / 2) / a.K[:, 0, 0].double()))
    assert bool(((fov >= 50 - 1e-3) & (fov <= 60 + 1e-3)).all())
    # no roll: world +z projects upwards (image -y) in every camera
    up = a.R[:, 1, :].double() @ torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    assert bool((up < 0).all())
    assert abs(a.R[:, 0, 2]).max() < 1e-6  # camera x horizontal
    rolled = random_rig(5, generator=torch.Generator().manual_seed(3), fov=(50.0, 60.0), roll=30.0)
    assert abs(rolled.R[:, 0, 2]).max() > 1e-3


def test_rig_bad_input():
    for kwargs in (
        {"n_cameras": 0},
        {"distance": (0.5, 0.4)},
        {"distance": (0.0, 0.4)},
        {"elevation": (-95.0, 10.0)},
        {"fov": (10.0, 190.0)},
        {"focal": None, "fov": None},
        {"principal_jitter": -1.0},
        {"roll": float("nan")},
    ):
        with pytest.raises(TorchhandError):
            random_rig(**{"n_cameras": 3, **kwargs})
    with pytest.raises(ShapeError):
        random_rig(3, target=(0.0, 0.0))
    with pytest.raises(ShapeError):
        random_rig(3, resolution=(0, 10))


def _seen_by_projection(cams, points):
    """Per sample and camera: every point projects on a pixel (the Cameras API, no radius)."""
    uv, depth = cams.project(points)  # (B, C, N, 2), (B, C, N)
    return cams.in_image(uv, depth).all(-1)


@pytest.mark.parametrize("min_views", [1, 3])
def test_placed_hands_are_fully_inside_k_views(model64, min_views):
    cams = random_rig(6, resolution=(128, 160), generator=torch.Generator().manual_seed(5), target=TARGET)
    poses = _poses(model64, 64)
    out = place_in_view(model64, poses, cams, min_views=min_views, generator=torch.Generator().manual_seed(6))
    assert out.accepted.shape == (64,) and bool(out.accepted.all())
    assert 0.0 <= out.rejection_rate <= 1.0 and out.views.shape == (64, 6)
    assert torch.equal(out.poses[:, 3:], poses[:, 3:])  # only the palm translation moved
    points, radius = hand_points(model64, out.poses)
    cams64 = cams.to(dtype=torch.float64)
    seen = _seen_by_projection(cams64, points)
    assert bool((seen.sum(-1) >= min_views).all())
    assert bool((seen | ~out.views).all())  # every view the placement counts sees the points
    assert torch.equal(views_containing(cams64, points, radius), out.views)
    # the cylinder-end spheres too: their points pushed out by the radius along the camera axes
    start, end, r, _ = model64.cylinders(out.poses)
    for c in range(6):
        axes = cams64.R[c]
        offsets = torch.cat([axes[:2], -axes[:2]])  # +-x, +-y of camera c
        ends = torch.cat([start, end], 1)[:, :, None, :] + torch.cat([r, r])[None, :, None, None] * offsets
        ok = _seen_by_projection(cams64[c], ends.flatten(1, 2))[:, 0]
        assert bool(ok[out.views[:, c]].all())


def test_narrow_field_of_view_rejects_more(model64):
    poses = _poses(model64, 200, seed=1)
    rates = {}
    for name, fov in (("narrow", (20.0, 25.0)), ("wide", (60.0, 70.0))):
        cams = random_rig(8, generator=torch.Generator().manual_seed(7), fov=fov, distance=(0.5, 0.6))
        out = place_in_view(model64, poses, cams, min_views=4, generator=torch.Generator().manual_seed(8), region=0.05)
        rates[name] = out.rejection_rate
        assert 0.0 <= out.rejection_rate <= 1.0
    assert rates["narrow"] > rates["wide"]


def test_placement_is_seeded_and_reports_failures(model64):
    cams = random_rig(4, generator=torch.Generator().manual_seed(2))
    poses = _poses(model64, 16, seed=3)
    a = place_in_view(model64, poses, cams, min_views=2, generator=torch.Generator().manual_seed(1))
    b = place_in_view(model64, poses, cams, min_views=2, generator=torch.Generator().manual_seed(1))
    assert torch.equal(a.poses, b.poses) and a.rejection_rate == b.rejection_rate
    tiny = random_rig(4, resolution=(16, 16), generator=torch.Generator().manual_seed(2), fov=(2.0, 3.0))
    out = place_in_view(model64, poses, tiny, min_views=4, generator=torch.Generator().manual_seed(1), max_tries=3)
    assert not bool(out.accepted.any()) and out.rejection_rate == 1.0 and bool((out.draws == 3).all())
    with pytest.raises(TorchhandError):
        place_in_view(model64, poses, cams, min_views=5)
    with pytest.raises(TorchhandError):
        place_in_view(model64, poses, cams, max_tries=0)
    with pytest.raises(ShapeError):
        place_in_view(model64, poses[:, :20], cams)


def test_views_containing_agrees_with_points_on_the_cylinder_surfaces(model64):
    """The sphere test (fast path) against many points on every cylinder's surface and caps (naive path)."""
    cams = random_rig(6, resolution=(96, 128), generator=torch.Generator().manual_seed(9), fov=(35.0, 45.0))
    poses = _poses(model64, 48, seed=4)
    g = torch.Generator().manual_seed(10)
    poses[:, :3] = 0.12 * (2 * torch.rand(48, 3, generator=g, dtype=torch.float64) - 1)  # some cut by the borders
    points, radius = hand_points(model64, poses)
    fast = views_containing(cams.to(dtype=torch.float64), points, radius)
    start, end, r, _ = model64.cylinders(poses)  # (B, P, 3), (P,)
    axis = end - start
    a = axis / axis.norm(dim=-1, keepdim=True)
    e1 = torch.linalg.cross(a, torch.tensor([0.3, 0.5, 0.8], dtype=torch.float64).expand_as(a))
    e1 = e1 / e1.norm(dim=-1, keepdim=True)
    e2 = torch.linalg.cross(a, e1)
    t = torch.linspace(0, 1, 9, dtype=torch.float64)
    phi = torch.linspace(0, 2 * math.pi, 25, dtype=torch.float64)[:-1]
    ring = phi.cos()[:, None, None, None] * e1 + phi.sin()[:, None, None, None] * e2  # (24, B, P, 3)
    surface = start + t[:, None, None, None, None] * axis + r[:, None] * ring[None]  # (9, 24, B, P, 3)
    surface = surface.permute(2, 0, 1, 3, 4).reshape(48, -1, 3)
    naive = _seen_by_projection(cams.to(dtype=torch.float64), torch.cat([surface, points], 1))
    assert bool((naive | ~fast).all())  # whatever the sphere test accepts, every surface point confirms
    assert fast.any() and not fast.all()  # the test cut some hands and kept others
    assert (naive & ~fast).float().mean() < 0.1  # and it is not much stricter than the surface points


def test_placement_in_float32(model64):
    model = HandModel()  # float32
    cams = random_rig(5, generator=torch.Generator().manual_seed(11))
    poses = _poses(model64, 32, seed=5).float()
    out = place_in_view(model, poses, cams, min_views=2, generator=torch.Generator().manual_seed(12))
    assert out.poses.dtype == torch.float32 and bool(out.accepted.all())
    seen = _seen_by_projection(cams.to(dtype=torch.float64), hand_points(model64, out.poses.double())[0])
    assert bool((seen.sum(-1) >= 2).all())
