"""The estimator on bad or unusual input (issue 9): empty and sparse frames, no voxels at all (N = 0), mixed
dtypes, data far from the origin, and inverse kinematics on noisy, mis-scaled or mirrored keypoints."""

import pytest
import torch

from torchhand.errors import DeviceError, DTypeError, ShapeError
from torchhand.estimate.em import ECMConfig, ecm
from torchhand.estimate.likelihood import estimate_voxel_size, expected_voxels
from torchhand.estimate.track_config import TrackConfig
from torchhand.estimate.tracker import track
from torchhand.hand.model import HandModel
from torchhand.layout import PALM_T
from torchhand.observe.simulate import SimulationConfig, simulate_voxels

from .conftest import fill_frames, random_poses


# ---------------------------------------------------------------- sparse frames (item 4)
def test_sparse_frame_keeps_its_start_and_is_flagged(model):
    """A frame of one voxel (or a few dozen) is ``sparse``: it keeps its start and is not converged (before, one
    voxel moved the pose 4 cm and reported convergence); full, half-dropped and empty frames are not sparse."""
    truth = model.clamp(random_poses(model, 4, seed=2, rot=0.3, trans=0.02))
    pts, mask, _ = fill_frames(model, truth, 0.003)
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


def test_sparse_fraction_is_checked():
    with pytest.raises(ValueError, match="sparse_fraction"):
        ECMConfig(sparse_fraction=-0.1)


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
    pts, mask, _ = fill_frames(model, truth, 0.003)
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


# ---------------------------------------------------------------- no voxels at all: N = 0 (item 3)
@pytest.mark.parametrize("method", ["exact", "paper"])
def test_ecm_without_any_voxel_slot(model, method):
    """``points (B, 0, 3)`` (what ``simulate --drop 1.0`` writes; an IndexError in mixture.py before): every
    frame is empty and keeps its start."""
    init = model.clamp(random_poses(model, 2, seed=1, rot=0.3, trans=0.02))
    pts = torch.zeros(2, 0, 3, dtype=torch.float64)
    est, lw, info = ecm(model, pts, torch.zeros(2, 0, dtype=torch.bool), init, config=ECMConfig(method=method))
    assert torch.equal(est, init) and torch.isfinite(lw).all()
    assert info.empty.all() and not info.sparse.any() and not info.converged.any()
    assert (info.loglik == 0).all() and (info.iterations == 0).all()


def test_track_without_any_voxel_slot(model):
    init = model.clamp(random_poses(model, 2, seed=1, rot=0.3, trans=0.02))
    res = track(model, torch.zeros(2, 4, 0, 3, dtype=torch.float64), torch.zeros(2, 4, 0, dtype=torch.bool), init)
    assert res.empty.all() and not res.sparse.any() and not res.converged.any()
    assert torch.equal(res.pose, init[:, None].expand(2, 4, -1))
    assert torch.isfinite(res.keypoints).all() and torch.isfinite(res.weights).all()
    kp = model.fit_keypoints(model.keypoints(init))
    res = track(
        model,
        torch.zeros(2, 3, 0, 3, dtype=torch.float64),
        torch.zeros(2, 3, 0, dtype=torch.bool),
        init_keypoints=model.keypoints(init),
    )
    assert torch.allclose(res.pose, kp[:, None].expand(2, 3, -1))


def test_track_without_frames(model):
    with pytest.raises(ShapeError, match="at least one frame"):
        track(
            model,
            torch.zeros(1, 0, 5, 3, dtype=torch.float64),
            torch.zeros(1, 0, 5, dtype=torch.bool),
            model.rest_pose(1),
        )


# ---------------------------------------------------------------- mixed dtypes (item 6)
def test_ecm_mixed_dtypes_are_a_dtype_error(model, model32):
    truth = model.clamp(random_poses(model, 1, seed=6, rot=0.2, trans=0.01))
    pts, mask, _ = fill_frames(model, truth)
    # float64 points, float32 model (an untyped RuntimeError before)
    with pytest.raises(DTypeError, match=r"points: expected torch.float32 like the model, got torch.float64"):
        ecm(model32, pts, mask, truth.float())
    # float32 points, float64 model
    with pytest.raises(DTypeError, match=r"points: expected torch.float64 like the model, got torch.float32"):
        ecm(model, pts.float(), mask, truth)
    # float32 start with a float64 model and float64 points, and the reverse
    with pytest.raises(DTypeError, match=r"init: expected torch.float64 like the model, got torch.float32"):
        ecm(model, pts, mask, truth.float())
    with pytest.raises(DTypeError, match=r"init: expected torch.float32 like the model, got torch.float64"):
        ecm(model32, pts.float(), mask, truth)
    lw = torch.full((1, 17), -(17.0**0.5))
    with pytest.raises(DTypeError, match=r"log_weights: expected torch.float64"):
        ecm(model, pts, mask, truth, lw)


def test_track_mixed_dtypes(model, model32):
    """Points must have the model's dtype (a DTypeError names both); the start (pose or keypoints) is cast to it,
    as documented."""
    truth = model.clamp(random_poses(model, 2, seed=6, rot=0.2, trans=0.01))
    pts, mask, _ = fill_frames(model, truth)
    with pytest.raises(DTypeError, match=r"points: expected torch.float32 like the model, got torch.float64"):
        track(model32, pts[None], mask[None], truth[:1].float())
    with pytest.raises(DTypeError, match=r"points: expected torch.float64 like the model, got torch.float32"):
        track(model, pts[None].float(), mask[None], truth[:1])
    a = track(model, pts[None], mask[None], truth[:1])
    b = track(model, pts[None], mask[None], truth[:1].float())  # a float32 start, cast
    assert b.pose.dtype == torch.float64 and torch.allclose(a.pose, b.pose, atol=1e-4)
    c = track(model32, pts[None].float(), mask[None], truth[:1])  # a float64 start, cast
    assert c.pose.dtype == torch.float32 and torch.isfinite(c.pose).all()
    d = track(model, pts[None], mask[None], init_keypoints=model.keypoints(truth[:1]).float())
    assert d.pose.dtype == torch.float64


@pytest.mark.gpu
def test_device_mismatch_stays_a_device_error(model):
    truth = model.clamp(random_poses(model, 1, seed=6, rot=0.2, trans=0.01))
    pts, mask, _ = fill_frames(model, truth)
    with pytest.raises(DeviceError):
        ecm(model, pts.cuda(), mask.cuda(), truth.cuda())
    with pytest.raises(DeviceError):
        ecm(model, pts, mask, truth.cuda())
    with pytest.raises(DeviceError):
        track(model, pts[None], mask[None], truth.cuda())


# ---------------------------------------------------------------- far from the origin (item 9)
def test_voxel_size_far_from_the_origin(model32):
    """The spacing estimate at 100 m equals the one at the origin in float32 (10x too large before: 31 mm)."""
    pts, mask, _ = fill_frames(model32, model32.rest_pose(1), 0.003)
    at_origin = estimate_voxel_size(pts, mask)
    for shift in (1.0, 5.0, 100.0, -100.0):
        far = estimate_voxel_size(pts + torch.tensor([shift, 0.3 * shift, 0.0]), mask)
        assert abs(far.item() - at_origin.item()) < 1e-5, shift


@pytest.mark.parametrize("method", ["exact", "paper"])
def test_track_far_from_the_origin(model32, method):
    """A jittered sequence tracked 100 m from the origin in float32 gives the keypoints of the same voxels
    tracked near the origin (within 0.1 mm: 6 mm (exact) and 10 mm (paper) apart before).

    "The same voxels": the shifted sequence minus the shift, which is exact. Shifting the data by 100 m in
    float32 rounds each coordinate to 7.6 um; that rounding is in the data, and a perturbation of that size at
    the origin moves this estimator's result by up to 0.8 mm (exact) or 3.6 mm (paper) already, its stopping
    rule (``ECMConfig.tol``, ``step_tol``) being far looser than that: the looser bound below is that.
    """
    from torchhand.hand import motions

    gt = motions.wave(model32, 50)[:12:2]
    pts, mask, _ = simulate_voxels(model32, gt, SimulationConfig(jitter=0.001, seed=3))
    shift = torch.tensor([100.0, 0.0, 0.0])
    far = pts + shift
    far_init = gt[:1].clone()
    far_init[:, PALM_T] += shift
    config = TrackConfig(ecm=ECMConfig(method=method))
    res_far = track(model32, far[None], mask[None], far_init, config=config)
    res_near = track(model32, (far - shift)[None], mask[None], gt[:1], config=config)
    res_orig = track(model32, pts[None], mask[None], gt[:1], config=config)
    assert torch.equal(res_far.iterations, res_near.iterations)
    assert (res_far.keypoints - shift - res_near.keypoints).norm(dim=-1).max() < 1e-4
    assert torch.allclose(res_far.pose[..., PALM_T] - shift, res_near.pose[..., PALM_T], atol=1e-4)
    assert (res_far.keypoints - shift - res_orig.keypoints).norm(dim=-1).max() < (1e-3 if method == "exact" else 4e-3)
