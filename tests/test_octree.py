"""Tests of torchhand.observe.octree: the coarse-to-fine lattice hull equals the exhaustive point test, agrees
with the grid carving of sfs, reports a box that cuts the hull, and rejects bad input."""

from __future__ import annotations

import pytest
import torch

from torchhand.errors import DTypeError, ObservationError, ShapeError, TorchhandError
from torchhand.hand.prior import PosePrior
from torchhand.observe import voxels
from torchhand.observe.grid import Grid
from torchhand.observe.octree import carve_lattice
from torchhand.observe.rigs import place_in_view, random_rig
from torchhand.observe.samples import per_sample_silhouette_noise
from torchhand.observe.sfs import carve, occupancy_to_points
from torchhand.observe.simulate import render_sequence, simulate_voxels

VS = 0.006


@pytest.fixture(scope="module")
def scene(model32):
    g = torch.Generator().manual_seed(4)
    B = 3
    poses = PosePrior(model32).sample(B, generator=g, orientation="uniform")
    rig = random_rig(5, (80, 96), generator=g, dtype=torch.float32)
    poses = place_in_view(model32, poses, rig, min_views=5, generator=g).poses
    sil = render_sequence(model32, poses, rig)
    pts, mask, _ = simulate_voxels(model32, poses)
    lo, hi = voxels.masked_bounds(pts, mask)
    K, T = rig.K.expand(B, -1, -1, -1), rig.T_cam_world.expand(B, -1, -1, -1)
    return dict(rig=rig, sil=sil, K=K, T=T, lo=lo - 0.03, hi=hi + 0.03, pts=pts, mask=mask)


def _keys(points, mask, vs=VS):
    idx = torch.round(points.double() / vs).long()
    return [set(map(tuple, idx[b][mask[b]].tolist())) for b in range(points.shape[0])]


@pytest.mark.parametrize("levels", [1, 2, 4])
def test_coarse_to_fine_equals_the_exhaustive_test(scene, levels):
    args = (scene["sil"], scene["K"], scene["T"], VS, scene["lo"], scene["hi"])
    ref, ref_mask, ref_box = carve_lattice(*args, dilate=1, levels=0)
    got, mask, on_box = carve_lattice(*args, dilate=1, levels=levels)
    assert torch.equal(got, ref) and torch.equal(mask, ref_mask) and torch.equal(on_box, ref_box)
    assert (mask.sum(1) > 50).all() and (on_box == 0).all()
    # per-frame camera counts: one frame with a blank camera carved from the others
    noisy = per_sample_silhouette_noise(scene["sil"], missing_camera=torch.tensor([-1, 2, -1]))
    need = torch.tensor([5, 4, 5])
    a = carve_lattice(noisy, *args[1:], min_cameras=need, dilate=1, levels=0)
    b = carve_lattice(noisy, *args[1:], min_cameras=need, dilate=1, levels=levels)
    assert all(torch.equal(x, y) for x, y in zip(a, b))
    assert int(a[1][1].sum()) >= int(ref_mask[1].sum())  # one camera fewer carves less away


def test_lattice_hull_agrees_with_grid_carving_and_holds_the_solid(scene):
    rig, sil = scene["rig"], scene["sil"]
    pts, mask, _ = carve_lattice(sil, scene["K"], scene["T"], VS, scene["lo"], scene["hi"], dilate=1)
    for b in range(sil.shape[0]):
        lo = torch.ceil(scene["lo"][b].double() / VS) * VS
        shape = tuple(int(v) for v in torch.floor(scene["hi"][b].double() / VS) - torch.ceil(scene["lo"][b] / VS) + 1)
        grid = Grid(lo, VS, shape)  # the same lattice points as the box
        ref_pts, ref_mask = occupancy_to_points(carve(sil[b : b + 1], rig, grid, dilate=1), grid)
        mine, theirs = _keys(pts[b : b + 1], mask[b : b + 1])[0], _keys(ref_pts, ref_mask)[0]
        assert len(mine ^ theirs) <= 0.002 * len(theirs)  # round-off at pixel edges only
    solid = _keys(scene["pts"], scene["mask"])
    hull = _keys(pts, mask)
    held = sum(len(s & h) for s, h in zip(solid, hull)) / sum(len(s) for s in solid)
    assert held >= 0.99


def test_a_box_that_cuts_the_hull_is_reported(scene):
    mid = (scene["lo"] + scene["hi"]) / 2
    _, mask, on_box = carve_lattice(scene["sil"], scene["K"], scene["T"], VS, mid - 0.02, mid + 0.02, dilate=1)
    assert (on_box > 0).all() and (on_box <= mask.sum(1)).all()


def test_bad_input(scene):
    sil, K, T, lo, hi = scene["sil"], scene["K"], scene["T"], scene["lo"], scene["hi"]
    with pytest.raises(ShapeError):
        carve_lattice(sil[:, :3], K, T, VS, lo, hi)
    with pytest.raises(ShapeError):
        carve_lattice(sil, K[:2], T, VS, lo, hi)
    with pytest.raises(DTypeError):
        carve_lattice(sil.long(), K, T, VS, lo, hi)
    with pytest.raises(TorchhandError, match="min_cameras"):
        carve_lattice(sil, K, T, VS, lo, hi, min_cameras=6)
    with pytest.raises(TorchhandError, match="min_cameras"):
        carve_lattice(sil, K, T, VS, lo, hi, min_cameras=torch.tensor([5, 0, 5]))
    with pytest.raises(TorchhandError, match="levels"):
        carve_lattice(sil, K, T, VS, lo, hi, levels=-1)
    with pytest.raises(TorchhandError, match="voxel_size"):
        carve_lattice(sil, K, T, 0.0, lo, hi)
    with pytest.raises(ObservationError, match="no lattice point"):
        carve_lattice(sil, K, T, VS, hi, lo)
    with pytest.raises(TorchhandError, match="missing_camera"):
        per_sample_silhouette_noise(sil, missing_camera=torch.tensor([0, 5, 0]))
    with pytest.raises(TorchhandError, match="fraction"):
        per_sample_silhouette_noise(sil, flip=torch.tensor([0.0, 2.0, 0.0]))
    with pytest.raises(ShapeError):
        per_sample_silhouette_noise(sil, flip=torch.tensor([0.0, 0.1]))


def test_per_sample_silhouette_noise(scene):
    sil = scene["sil"]
    g = torch.Generator().manual_seed(0)
    out = per_sample_silhouette_noise(sil, erode=torch.tensor([0, 1, 0]), dilate=torch.tensor([2, 0, 0]), generator=g)
    on = sil.flatten(1).sum(1)
    got = out.flatten(1).sum(1)
    assert got[0] > on[0] and got[1] < on[1] and got[2] == on[2]
    flipped = per_sample_silhouette_noise(sil, flip=torch.tensor([0.0, 0.01, 0.1]), generator=g)
    frac = (flipped ^ sil).flatten(1).float().mean(1)
    assert frac[0] == 0 and 0.005 < frac[1] < 0.015 and 0.09 < frac[2] < 0.11
    blank = per_sample_silhouette_noise(sil, missing_camera=torch.tensor([-1, 0, 4]))
    assert torch.equal(blank[0], sil[0]) and not blank[1, 0].any() and not blank[2, 4].any()
    assert torch.equal(blank[1, 1:], sil[1, 1:])


def test_any_silhouettes_give_the_exhaustive_result(scene):
    # the block test is conservative for any images: blobs at the borders and corners, an empty camera
    g = torch.Generator().manual_seed(1)
    sil = torch.zeros_like(scene["sil"])
    B, C, H, W = sil.shape
    for b in range(B):
        for c in range(C):
            r, q = int(torch.randint(H - 8, (1,), generator=g)), int(torch.randint(W - 8, (1,), generator=g))
            sil[b, c, r : r + 30, q : q + 40] = True
    sil[0, :, -5:, -5:] = True  # the bottom-right corner
    sil[1, :, :3, :] = True  # the top rows
    sil[2, 4] = False  # an empty camera, left out by the frame's camera count
    sil |= torch.rand(sil.shape, generator=g) < 0.01
    need = torch.tensor([3, 3, 3])
    args = (sil, scene["K"], scene["T"], VS, scene["lo"], scene["hi"], need)
    ref = carve_lattice(*args, levels=0)
    assert int(ref[1].sum()) > 100  # blobs seen by three cameras carve something
    for levels in (2, 4):
        got = carve_lattice(*args, levels=levels)
        assert all(torch.equal(a, b) for a, b in zip(ref, got))
