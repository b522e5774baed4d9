"""Tests of torchhand.observe.samples: batched occupancy grids, projected keypoints, the voxels sample."""

from __future__ import annotations

import pytest
import torch

from torchhand.errors import ShapeError, TorchhandError
from torchhand.hand import motions
from torchhand.observe.cameras import default_rig
from torchhand.observe.grid import Grid
from torchhand.observe.samples import hand_centred_origin, occupancy_grid, project_keypoints, voxel_samples
from torchhand.observe.sfs import points_to_occupancy


def test_occupancy_grid_matches_the_single_grid_conversion():
    g = torch.Generator().manual_seed(0)
    points = torch.rand(3, 50, 3, generator=g, dtype=torch.float64) * 0.05
    mask = torch.rand(3, 50, generator=g) < 0.8
    origin = torch.rand(3, 3, generator=g, dtype=torch.float64) * 0.01
    grid, outside = occupancy_grid(points, mask, origin, 0.004, 10)
    for b in range(3):
        ref = points_to_occupancy(points[b : b + 1], mask[b : b + 1], Grid(origin[b], 0.004, (10, 10, 10)))[0]
        assert torch.equal(grid[b], ref)
        idx = torch.round((points[b] - origin[b]) / 0.004)
        assert int(outside[b]) == int((mask[b] & ~((idx >= 0) & (idx < 10)).all(-1)).sum())
    with pytest.raises(ShapeError):
        occupancy_grid(points, mask[:, :10], origin, 0.004, 10)
    with pytest.raises(TorchhandError):
        occupancy_grid(points, mask, origin, 0.004, 0)


def test_hand_centred_cube_holds_every_voxel_on_its_cells(model32):
    poses = motions.wave(model32, 50)[::10]
    s = voxel_samples(model32, poses, voxel_size=0.004, grid_size=64)
    assert s["grid"].shape == (5, 64, 64, 64) and (s["grid_outside"] == 0).all()
    # filled voxels lie on the lattice, and the cube is on its phase: one cell per voxel
    assert torch.equal(s["grid"].flatten(1).sum(1), s["mask"].sum(1))
    centre = s["grid_origin"] + 0.004 * 31.5
    lo = torch.where(s["mask"][..., None], s["points"], 1e9).amin(1)
    hi = torch.where(s["mask"][..., None], s["points"], -1e9).amax(1)
    assert ((centre - 0.5 * (lo + hi)).abs() <= 0.004).all()
    torch.testing.assert_close(s["keypoints"], model32.keypoints(poses))
    assert s["labels"][s["mask"]].min() >= 0 and s["labels"][s["mask"]].max() <= 15
    assert (s["side"] == 0).all() and torch.equal(s["pose"], poses)
    small = voxel_samples(model32, poses[:1], voxel_size=0.004, grid_size=16)
    assert int(small["grid_outside"][0]) > 0  # a cube too small for the hand says how much it missed
    empty = hand_centred_origin(torch.zeros(1, 4, 3), torch.zeros(1, 4, dtype=torch.bool), 8, 0.01)
    assert ((empty + 0.01 * 3.5).abs() <= 0.005 + 1e-9).all()  # centred at the origin, to half a cell


def test_project_keypoints_matches_the_cameras(model32):
    rig = default_rig(3, resolution=64)
    poses = motions.wave(model32, 50)[:4]
    kp = model32.keypoints(poses)
    B = kp.shape[0]
    K = rig.K.expand(B, -1, -1, -1)
    T = rig.T_cam_world.expand(B, -1, -1, -1)
    uv, flag = project_keypoints(kp, K, T, rig.image_size)
    ref_uv, depth = rig.project(kp.reshape(-1, 3))
    ref = ref_uv.reshape(3, B, 21, 2).transpose(0, 1)
    torch.testing.assert_close(uv, ref, atol=1e-4, rtol=1e-5)
    assert torch.equal(flag, rig.in_image(ref_uv, depth).reshape(3, B, 21).transpose(0, 1))
    behind = kp.clone()
    behind[0] = -10 * behind[0] + rig.centers()[0]  # far behind camera 0's position
    _, f2 = project_keypoints(behind, K, T, rig.image_size)
    assert f2.shape == (B, 3, 21)


def test_per_frame_hull_grids_carve_the_same_hulls(model32):
    from torchhand.observe.simulate import render_sequence, visual_hull

    rig = default_rig(4, resolution=64)
    poses = motions.wave(model32, 50)[:2].clone()
    poses[1, :3] += torch.tensor([0.03, 0.0, 0.0])  # two hands apart
    sil = render_sequence(model32, poses, rig)
    shared, smask, grid = visual_hull(sil, rig, 0.006)
    own, omask, none = visual_hull(sil, rig, 0.006, shared_grid=False)
    assert grid is not None and none is None
    for t in range(2):  # the same volume, on each frame's own lattice
        n_shared, n_own = int(smask[t].sum()), int(omask[t].sum())
        assert abs(n_shared - n_own) <= 0.1 * n_shared
        c_shared = shared[t][smask[t]].mean(0)
        c_own = own[t][omask[t]].mean(0)
        assert (c_shared - c_own).norm() < 0.006
