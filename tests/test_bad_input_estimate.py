"""The estimator on bad or unusual input (issue 9): empty and sparse frames, no voxels at all (N = 0), mixed
dtypes, data far from the origin, and inverse kinematics on noisy, mis-scaled or mirrored keypoints."""

import pytest
import torch

from torchhand.estimate.ecm import ECMConfig, ecm, estimate_voxel_size, expected_voxels
from torchhand.estimate.tracker import track
from torchhand.hand.model import HandModel
from torchhand.observe import voxels
from torchhand.observe.simulate import SimulationConfig, simulate_voxels

from .conftest import random_poses


@pytest.fixture(scope="module")
def model():
    return HandModel(dtype=torch.float64)


def _frames(model, pose, voxel_size=0.004):
    s, e, r, seg = model.cylinders(pose)
    return voxels.fill_cylinders(s, e, r, seg, voxel_size)


# ---------------------------------------------------------------- sparse frames (item 4)
def test_sparse_frame_keeps_its_start_and_is_flagged(model):
    """A frame of one voxel (or a few dozen) is ``sparse``: it keeps its start and is not converged (before, one
    voxel moved the pose 4 cm and reported convergence); full, half-dropped and empty frames are not sparse."""
    truth = model.clamp(random_poses(model, 4, seed=2, rot=0.3, trans=0.02))
    pts, mask, _ = _frames(model, truth, 0.003)
    g = torch.Generator().manual_seed(0)
    mask[1] &= torch.rand(mask[1].shape, generator=g, dtype=torch.float64) < 0.5  # half the voxels dropped
    keep = mask[2].nonzero()[:1, 0]
    mask[2] = False
    mask[2, keep] = True  # one voxel
    mask[3, 40:] = False  # a few dozen voxels (their spacing still tells the voxel size)
    init = model.clamp(truth + 0.02)
    est, _, info = ecm(model, pts, mask, init)
    assert info.sparse.tolist() == [False, False, True, True] and not info.empty.any()
    assert info.converged.tolist()[:2] == [True, True] and not info.converged[2:].any()
    assert torch.equal(est[2:], init[2:])
    assert (info.loglik[2:] == 0).all()
    # an empty frame is empty, not sparse
    mask[0] = False
    _, _, info = ecm(model, pts, mask, init)
    assert info.empty[0] and not info.sparse[0]
    # the flag can be switched off: then the one-voxel frame is fitted
    est, _, info = ecm(model, pts, mask, init, config=ECMConfig(sparse_fraction=0.0))
    assert not info.sparse.any() and not torch.equal(est[2], init[2])


def test_sparse_threshold_against_the_simulations():
    """The default fraction flags none of the simulated wave's frames, with half or 90% of the voxels dropped or
    a 2 mm jitter (which makes the spacing estimate small), and every frame of 1 to 50 voxels."""
    from torchhand.hand import motions

    model = HandModel()
    gt = motions.wave(model, 50)[::10]
    frac = ECMConfig().sparse_fraction
    for noise in ({}, {"drop": 0.5}, {"drop": 0.9}, {"jitter": 0.002}):
        cfg = SimulationConfig(**noise)
        pts, mask, _ = simulate_voxels(model, gt, cfg)
        expected = expected_voxels(model, estimate_voxel_size(pts, mask))
        assert (mask.sum(1) >= frac * expected).all(), cfg
    assert 50 < frac * expected_voxels(model, 0.003) < 0.1 * expected_voxels(model, 0.003)


def test_track_sparse_frame_keeps_the_previous_pose(model):
    truth = model.clamp(random_poses(model, 3, seed=4, rot=0.2, trans=0.01))
    pts, mask, _ = _frames(model, truth, 0.003)
    mask[1, 1:] = False  # frame 1: one voxel
    scattered = mask[2].nonzero()[::100, 0]
    mask[2] = False
    mask[2, scattered] = True  # frame 2: a few voxels far apart (the voxel size is the sequence's, from frame 0)
    res = track(model, pts[None], mask[None], init_pose=truth[:1])
    assert res.sparse[0].tolist() == [False, True, True] and not res.empty.any()
    assert torch.equal(res.pose[0, 1], res.pose[0, 0]) and torch.equal(res.pose[0, 2], res.pose[0, 0])
    assert not res.converged[0, 1:].any() and res.converged[0, 0]
    one = res.sequence(0)
    assert one.sparse.shape == (1, 3)
