import math

import pytest
import torch

from torchhand.errors import DTypeError, ObservationError, ShapeError, TorchhandError
from torchhand.observe.cameras import Cameras, default_rig, look_at
from torchhand.observe.grid import Grid
from torchhand.observe.render import drop_camera, render_silhouettes
from torchhand.observe.sfs import (
    ProjectionCache,
    carve,
    occupancy_to_points,
    points_to_occupancy,
    project_grid,
)

RADIUS = 0.05  # sphere radius (m)


def _render_sphere(cams: Cameras, center: torch.Tensor, radius: float) -> torch.Tensor:
    """Exact silhouettes ``(1, C, H, W)`` of a sphere: the ray through a pixel centre meets the sphere."""
    H, W = cams.image_size
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    pix = torch.stack([u, v, torch.ones_like(u)], -1).reshape(-1, 3)
    K = cams.K.double()
    d = pix @ torch.linalg.inv(K).transpose(-1, -2)  # (C, HW, 3) camera-frame directions
    c = (cams.R.double() @ center.double()) + cams.t.double()  # (C, 3) sphere centre in each camera
    dd = (d * d).sum(-1)
    dc = (d * c[:, None]).sum(-1)
    cc = (c * c).sum(-1)[:, None]
    hit = (dc * dc - dd * (cc - radius**2) >= 0) & (dc > 0)
    return hit.view(1, cams.num_cameras, H, W)


@pytest.fixture(scope="module")
def sphere_scene():
    cams = default_rig(8, distance=0.45, resolution=96)
    center = torch.tensor([0.004, -0.003, 0.002])
    sil = _render_sphere(cams, center, RADIUS)
    grid = Grid.from_box(torch.full((3,), -0.07), torch.full((3,), 0.07), voxel_size=0.0035)
    return cams, center, sil, grid


def _pixel_footprint(cams: Cameras) -> float:
    """Metres spanned by one pixel at the farthest depth of the scene (distance + radius)."""
    return (0.45 + RADIUS) / float(cams.K[:, 0, 0].min())


def test_grid_centers_bounds_and_from_box():
    grid = Grid(torch.tensor([0.1, 0.2, 0.3]), 0.01, (4, 5, 6))
    c = grid.centers()
    assert c.shape == (4, 5, 6, 3)
    torch.testing.assert_close(c[0, 0, 0], grid.origin)
    torch.testing.assert_close(c[3, 4, 5], grid.origin + 0.01 * torch.tensor([3.0, 4.0, 5.0]))
    lo, hi = grid.bounds()
    torch.testing.assert_close(lo, grid.origin - 0.005)
    torch.testing.assert_close(hi, grid.origin + 0.01 * torch.tensor([4.0, 5.0, 6.0]) - 0.005)
    g = Grid.from_box([-0.1, 0.0, 0.2], [0.1, 0.05, 0.2], 0.02)
    lo, hi = g.bounds()
    assert bool((lo <= torch.tensor([-0.1, 0.0, 0.2], dtype=lo.dtype) + 1e-9).all())
    assert bool((hi >= torch.tensor([0.1, 0.05, 0.2], dtype=hi.dtype) - 1e-9).all())
    with pytest.raises(TorchhandError):
        Grid([0, 0, 0], -1.0, (2, 2, 2))
    with pytest.raises(ShapeError):
        Grid([0, 0, 0], 0.1, (2, 0, 2))


def test_around_points_covers_valid_points():
    g = torch.Generator().manual_seed(0)
    pts = torch.randn(2, 30, 3, generator=g) * 0.05
    mask = torch.ones(2, 30, dtype=torch.bool)
    mask[1, :5] = False
    pts[1, :5] = 10.0  # masked outliers must not widen the grid
    grid = Grid.around_points(pts, voxel_size=0.005, margin=0.01, mask=mask)
    lo, hi = grid.bounds()
    valid = pts[mask]
    assert bool((valid.amin(0) - 0.01 >= lo - 1e-6).all()) and bool((valid.amax(0) + 0.01 <= hi + 1e-6).all())
    assert bool((hi - lo < 0.5).all())
    assert grid.origin.dtype == pts.dtype
    fixed = Grid.around_points(pts[0], voxel_size=0.005, shape=(16, 16, 16))
    assert fixed.shape == (16, 16, 16)
    with pytest.raises(ObservationError):
        Grid.around_points(pts, 0.005, mask=torch.zeros(2, 30, dtype=torch.bool))


def test_projection_uses_kornia_convention():
    cams = default_rig(3, resolution=40)
    grid = Grid.from_box([-0.05] * 3, [0.05] * 3, 0.01)
    proj = project_grid(cams, grid)
    uv, depth = cams.project(grid.centers(torch.float32).reshape(-1, 3))
    seen = cams.in_image(uv, depth)
    assert torch.equal(proj.seen, seen)
    # align_corners=True: pixel 0 -> -1, pixel W-1 -> +1
    expect = uv / torch.tensor([39.0, 39.0]) * 2 - 1
    torch.testing.assert_close(proj.coords[:, 0][seen], expect[seen], atol=1e-4, rtol=0)


def test_carve_sphere(sphere_scene):
    cams, center, sil, grid = sphere_scene
    occ = carve(sil, cams, grid, dilate=1)[0]
    x = grid.centers(torch.float32)
    dist = (x - center).norm(dim=-1)
    inside = dist <= RADIUS
    # the 1-pixel dilation makes the hull conservative: every voxel centre inside the sphere is kept
    assert bool(occ[inside].all())
    # without dilation, nearest sampling may lose rim voxels only: all voxels one pixel inside are kept
    plain = carve(sil, cams, grid)[0]
    assert bool(plain[dist <= RADIUS - _pixel_footprint(cams)].all())
    # The hull of a sphere from 8 views is the intersection of 8 tangent cones; its exact volume at these voxel
    # centres (a voxel centre is in a camera's cone when its angle to the camera-sphere axis is <= asin(r / d))
    # is the reference. The carved hull must lie between that cone hull shrunk and grown by one pixel.
    rel = x.reshape(-1, 1, 3) - cams.centers()  # (N, C, 3)
    axis = center - cams.centers()
    cosang = (rel * axis).sum(-1) / (rel.norm(dim=-1) * axis.norm(dim=-1))
    half = torch.asin(RADIUS / axis.norm(dim=-1))
    pix_angle = 1.0 / float(cams.K[0, 0, 0])
    ang = torch.acos(cosang.clamp(-1, 1))
    cone_in = (ang <= half - pix_angle).all(-1).view(grid.shape)
    cone_out = (ang <= half + pix_angle).all(-1).view(grid.shape)
    assert bool((cone_in <= plain).all()) and bool((plain <= cone_out).all())
    # IoU against the true solid. The exact 8-cone hull at these voxel centres is the best any carving can do
    # (computed here: ~0.97, the cones of a well-spread rig hug a sphere). Nearest-pixel sampling moves each
    # cone's boundary by up to half a pixel either way (rounding, zero on average; ~1.7 mm, half a voxel, here),
    # so the carved IoU may fall below the cone hull's by a fraction of the one-voxel shell: we allow 0.05.
    cone = (ang <= half).all(-1).view(grid.shape)
    iou_cone = float((cone & inside).sum() / (cone | inside).sum())
    iou = float((plain & inside).sum() / (plain | inside).sum())
    assert iou_cone > 0.9
    assert iou > iou_cone - 0.05


def test_carve_rendered_cylinder_and_dtypes():
    cams = default_rig(8, resolution=64)
    start = torch.tensor([[[-0.04, -0.01, 0.0]]])
    end = torch.tensor([[[0.04, 0.02, 0.01]]])
    radius = torch.tensor([0.015])
    sil = render_silhouettes(start, end, radius, cams)
    grid = Grid.from_box([-0.07] * 3, [0.07] * 3, 0.005)
    occ = carve(sil, cams, grid, dilate=1)
    x = grid.centers(torch.float32)
    a = (end - start)[0, 0]
    rel = x - start[0, 0]
    h = rel @ a / a.norm()
    perp = (rel - h[..., None] * a / a.norm()).norm(dim=-1)
    inside = (h >= 0) & (h <= a.norm()) & (perp <= radius)
    assert int(inside.sum()) > 100 and bool(occ[0][inside].all())
    # bool, uint8 (0 / 255) and float silhouettes are the same observation
    assert torch.equal(carve(sil.to(torch.uint8) * 255, cams, grid, dilate=1), occ)
    assert torch.equal(carve(sil.float(), cams, grid, dilate=1), occ)
    with pytest.raises(DTypeError):
        carve(sil.to(torch.int32), cams, grid)


def test_batched_equals_loop(sphere_scene):
    cams, center, sil, grid = sphere_scene
    shifted = _render_sphere(cams, center + torch.tensor([0.01, 0.0, -0.005]), 0.04)
    small = _render_sphere(cams, center, 0.03)
    batch = torch.cat([sil, shifted, small])
    occ = carve(batch, cams, grid, dilate=1)
    for b in range(3):
        assert torch.equal(occ[b : b + 1], carve(batch[b : b + 1], cams, grid, dilate=1))


def test_min_cameras_survives_a_dropped_camera(sphere_scene):
    cams, center, sil, grid = sphere_scene
    full = carve(sil, cams, grid)
    dropped = drop_camera(sil, 3)
    with pytest.raises(ObservationError, match=r"frame\(s\) \[0\]"):
        carve(dropped, cams, grid)
    occ = carve(dropped, cams, grid, min_cameras=cams.num_cameras - 1)
    # the 7 remaining cameras must all agree: a superset of the full hull, still bounded
    assert bool((full <= occ).all())
    assert int(occ.sum()) < 2 * int(full.sum())
    assert torch.equal(occ, carve(sil[:, [0, 1, 2, 4, 5, 6, 7]], cams[[0, 1, 2, 4, 5, 6, 7]], grid))


def test_empty_hull_names_frames(sphere_scene):
    cams, center, sil, grid = sphere_scene
    batch = torch.cat([sil, torch.zeros_like(sil), sil, drop_camera(sil, 0)])
    with pytest.raises(ObservationError, match=r"frame\(s\) \[1, 3\] of 4"):
        carve(batch, cams, grid)
    occ = carve(batch, cams, grid, allow_empty=True)
    assert occ[[0, 2]].any() and not occ[[1, 3]].any()


def test_camera_that_sees_nothing_and_uncovered_grid():
    cams = default_rig(4, resolution=32)
    T = cams.T_cam_world.clone()
    eye = cams.centers()[2:3]
    T[2] = look_at(eye, eye * 2)[0]  # camera 2 looks away from the scene
    rig = Cameras(cams.K, T, cams.image_size)
    grid = Grid.from_box([-0.05] * 3, [0.05] * 3, 0.01)
    sil = torch.ones(1, 4, 32, 32, dtype=torch.bool)
    with pytest.raises(ObservationError, match=r"camera\(s\) \[2\] see no voxel"):
        carve(sil, rig, grid)
    # two cameras back to back at the origin: each sees one half of the grid, no voxel is seen by both
    eye = torch.zeros(2, 3)
    T2 = look_at(eye, torch.tensor([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]]))
    K2 = torch.tensor([[30.0, 0.0, 15.5], [0.0, 30.0, 15.5], [0.0, 0.0, 1.0]]).repeat(2, 1, 1)
    pair = Cameras(K2, T2, (32, 32))
    wide = Grid.from_box([-1.0, -0.2, -0.2], [1.0, 0.2, 0.2], 0.05)
    sil2 = torch.ones(1, 2, 32, 32, dtype=torch.bool)
    with pytest.raises(ObservationError, match="do not cover"):
        carve(sil2, pair, wide)
    # with unseen='ignore' a camera abstains where it cannot see: each half is kept by its own camera
    occ = carve(sil2, pair, wide, unseen="ignore")
    proj = project_grid(pair, wide)
    assert torch.equal(occ[0].reshape(-1), proj.seen.any(0))


def test_unseen_ignore_keeps_voxels_outside_one_image(sphere_scene):
    cams, center, sil, grid = sphere_scene
    proj = project_grid(cams, grid)
    partly = (proj.seen_count < cams.num_cameras).view(grid.shape)
    carved = carve(sil, cams, grid, dilate=1)
    ignored = carve(sil, cams, grid, dilate=1, unseen="ignore")
    assert bool((carved <= ignored).all())
    assert not bool(carved[0][partly].any())  # default: a camera that cannot see a voxel empties it


def test_carve_bad_shapes(sphere_scene):
    cams, center, sil, grid = sphere_scene
    with pytest.raises(ShapeError):
        carve(sil[0], cams, grid)
    with pytest.raises(ShapeError):
        carve(sil[:, :5], cams, grid)
    with pytest.raises(ShapeError):
        carve(sil[..., :50], cams, grid)
    with pytest.raises(TorchhandError):
        carve(sil, cams, grid, min_cameras=9)
    with pytest.raises(TorchhandError):
        carve(sil, cams, grid, unseen="maybe")


def test_from_silhouettes_bounds_the_hull(sphere_scene):
    cams, center, sil, grid = sphere_scene
    fitted = Grid.from_silhouettes(sil[0], cams, voxel_size=0.0035)
    lo, hi = fitted.bounds()
    # contains the sphere, and is not much bigger than its hull (two voxels of margin, coarse-pass slack)
    assert bool((lo < center - RADIUS).all()) and bool((hi > center + RADIUS).all())
    assert bool((hi - lo < 2 * RADIUS * 1.6).all())
    # the hull carved on the fitted grid is the whole hull: carving a larger grid adds no voxel
    occ_big = carve(sil, cams, grid, dilate=1)
    pts, mask = occupancy_to_points(occ_big, grid)
    flo, fhi = fitted.bounds()
    p = pts[mask]
    assert bool(((p >= flo.to(p.dtype)) & (p <= fhi.to(p.dtype))).all())
    with pytest.raises(ObservationError):
        Grid.from_silhouettes(torch.zeros_like(sil[0]), cams, 0.0035)
    with pytest.raises(ObservationError):
        Grid.from_silhouettes(sil[0, :1], cams[0], 0.0035)


def test_occupancy_points_round_trip():
    g = torch.Generator().manual_seed(0)
    grid = Grid(torch.tensor([-0.1, 0.0, 0.05]), 0.01, (6, 7, 8))
    occ = torch.rand(3, 6, 7, 8, generator=g) < 0.2
    occ[1] = False
    pts, mask = occupancy_to_points(occ, grid)
    counts = occ.flatten(1).sum(1)
    assert pts.shape == (3, int(counts.max()), 3) and torch.equal(mask.sum(1), counts)
    assert bool((pts[~mask] == 0).all())
    assert torch.equal(points_to_occupancy(pts, mask, grid), occ)
    # points are voxel centres
    idx, inside = grid.to_index(pts[mask])
    assert bool(inside.all())
    torch.testing.assert_close(pts[mask], grid.centers()[idx[:, 0], idx[:, 1], idx[:, 2]])
    # points outside the grid are dropped; masked points are ignored
    extra = torch.tensor([[[5.0, 5.0, 5.0], [-0.1, 0.0, 0.05]]]).expand(3, 2, 3)
    m = torch.tensor([[True, False]]).expand(3, 2)
    assert not bool(points_to_occupancy(extra, m, grid).any())
    empty_pts, empty_mask = occupancy_to_points(torch.zeros(2, 6, 7, 8, dtype=torch.bool), grid)
    assert empty_pts.shape == (2, 0, 3) and empty_mask.shape == (2, 0)


def test_round_trip_through_carve(sphere_scene):
    cams, center, sil, grid = sphere_scene
    occ = carve(sil, cams, grid)
    pts, mask = occupancy_to_points(occ, grid)
    assert torch.equal(points_to_occupancy(pts, mask, grid), occ)
    # the carved points' centroid is the sphere centre (symmetric rig errors average out to < 1 voxel)
    assert float((pts[mask].mean(0) - center).norm()) < grid.voxel_size


@pytest.mark.gpu
@pytest.mark.gpu
def test_carve_cuda_matches_cpu(sphere_scene):
    cams, center, sil, grid = sphere_scene
    cpu = carve(sil, cams, grid, dilate=1)
    gpu = carve(sil.cuda(), cams.to("cuda"), grid, dilate=1)
    assert int((gpu.cpu() != cpu).sum()) <= 1e-3 * cpu.numel()
    assert math.isfinite(float(gpu.sum()))


def test_projection_cache_is_held_by_its_owner():
    cams = default_rig(3, resolution=40)
    grid = Grid.from_box([-0.05] * 3, [0.05] * 3, 0.01)
    other = Grid.from_box([-0.05] * 3, [0.05] * 3, 0.02)
    cache = ProjectionCache(size=1)
    proj = cache.get(cams, grid)
    assert cache.get(cams, grid) is proj  # a hit
    assert ProjectionCache().get(cams, grid) is not proj  # no state shared between caches
    assert cache.get(cams, other) is not proj and len(cache) == 1  # the oldest entry is evicted
    assert cache.get(cams, grid) is not proj  # ... and recomputed on the next request
    torch.testing.assert_close(cache.get(cams, grid).coords, proj.coords)
    sil = torch.ones(2, 3, 40, 40, dtype=torch.bool)
    assert torch.equal(carve(sil, cams, grid, projection=cache), carve(sil, cams, grid))
    with pytest.raises(TorchhandError):
        ProjectionCache(size=0)
