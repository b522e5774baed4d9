import pytest
import torch

from torchhand.errors import ShapeError
from torchhand.estimate.ecm import ECMConfig, ecm
from torchhand.estimate.tracker import track
from torchhand.hand import motions
from torchhand.hand.model import HandModel
from torchhand.observe import voxels

from .conftest import random_poses


@pytest.fixture(scope="module")
def model():
    return HandModel(dtype=torch.float64)


def _frames(model, pose, voxel_size=0.004):
    s, e, r, seg = model.cylinders(pose)
    return voxels.fill_cylinders(s, e, r, seg, voxel_size)


def _kp_err(model, a, b):
    return (model.keypoints(a) - model.keypoints(b)).norm(dim=-1).mean(-1)


@pytest.mark.parametrize("method", ["exact", "paper"])
def test_recovers_perturbed_pose(model, method):
    truth = random_poses(model, 3, seed=21, rot=0.5, trans=0.05)
    truth = model.clamp(truth)
    pts, mask, _ = _frames(model, truth)
    g = torch.Generator().manual_seed(0)
    init = truth.clone()
    init[:, 6:] += 0.15 * torch.randn(3, 21, generator=g, dtype=torch.float64)
    init[:, :3] += 0.005 * torch.randn(3, 3, generator=g, dtype=torch.float64)
    init = model.clamp(init)
    # the paper's M-step in the paper's own setting: no outlier component
    est, lw, info = ecm(model, pts, mask, init, config=ECMConfig(method=method, outliers=method == "exact"))
    assert (_kp_err(model, est, truth) < _kp_err(model, init, truth)).all()
    assert (_kp_err(model, est, truth) < (0.002 if method == "exact" else 0.004)).all()
    assert torch.allclose(info.weights.sum(-1), torch.ones(3, dtype=torch.float64))
    assert info.weights.shape == (3, 17 if method == "exact" else 16)
    assert info.iterations.min() >= 1


def test_exact_never_lowers_the_objective(model):
    truth = model.clamp(random_poses(model, 2, seed=3, rot=0.3, trans=0.02))
    pts, mask, _ = _frames(model, truth)
    init = model.clamp(truth + 0.2)
    lls = []
    for it in (1, 2, 4, 8, 16):
        _, _, info = ecm(model, pts, mask, init, config=ECMConfig(max_iters=it, tol=0.0, step_tol=0.0))
        lls.append(info.loglik)
    for a, b in zip(lls, lls[1:]):
        assert (b >= a - 1e-6).all()


def test_batched_equals_singles(model):
    truth = model.clamp(random_poses(model, 3, seed=5, rot=0.3, trans=0.02))
    pts, mask, _ = _frames(model, truth)
    init = model.clamp(truth + 0.05)
    est, _, info = ecm(model, pts, mask, init)
    for i in range(3):
        n = int(mask[i].sum())
        e1, _, i1 = ecm(model, pts[i : i + 1, :n], mask[i : i + 1, :n], init[i : i + 1])
        assert torch.allclose(e1[0], est[i], atol=1e-6)
        assert i1.iterations[0] == info.iterations[i]


def test_empty_frame_and_hidden_segment(model):
    truth = model.clamp(random_poses(model, 2, seed=8, rot=0.3, trans=0.02))
    pts, mask, labels = _frames(model, truth)
    mask[0] = False  # frame 0 is empty
    mask[1] &= labels[1] != 6  # frame 1 has no voxels of the index distal segment
    init = model.clamp(truth + 0.02)
    for density in ("occupied", "box"):
        est, lw, info = ecm(model, pts, mask, init, config=ECMConfig(outlier_density=density))
        assert torch.isfinite(est).all() and torch.isfinite(lw).all()
        assert info.empty.tolist() == [True, False] and not info.converged[0]
        assert torch.equal(est[0], init[0])
        assert ((est[:, 6:] >= model.lower[6:]) & (est[:, 6:] <= model.upper[6:])).all()
    # with the bounding-box outlier density the hidden segment stays near where the prior puts it (the robust
    # occupied-volume density lets its neighbours take over its place: see ECMConfig.outlier_density)
    assert (model.keypoints(est[1])[8] - model.keypoints(truth[1])[8]).norm() < 0.01


def test_outlier_component_helps():
    model = HandModel(dtype=torch.float64)
    truth = model.clamp(random_poses(model, 2, seed=13, rot=0.3, trans=0.02))
    pts, mask, labels = _frames(model, truth)
    g = torch.Generator().manual_seed(1)
    pts, mask, labels = voxels.add_outliers(pts, mask, labels, 0.15, generator=g)
    errs = {}
    for outliers in (True, False):
        est, _, _ = ecm(model, pts, mask, truth, config=ECMConfig(outliers=outliers))
        errs[outliers] = _kp_err(model, est, truth).mean()
    assert errs[True] < errs[False]


def test_bad_input(model):
    with pytest.raises(ShapeError):
        ecm(model, torch.zeros(2, 10, 2, dtype=torch.float64), torch.ones(2, 10, dtype=torch.bool), model.rest_pose(2))
    with pytest.raises(ShapeError):
        ecm(model, torch.zeros(2, 10, 3, dtype=torch.float64), torch.ones(2, 9, dtype=torch.bool), model.rest_pose(2))
    with pytest.raises(ShapeError):
        ecm(model, torch.zeros(2, 10, 3, dtype=torch.float64), torch.ones(2, 10, dtype=torch.bool), model.rest_pose(3))
    with pytest.raises(ValueError):
        ECMConfig(method="magic")


def test_track_short_sequences_padded(model):
    gt = motions.wave(model, 50)[:10]
    pts, mask, _ = _frames(model, gt)
    # two sequences: the second is the first shifted, with its last two frames missing (padding)
    pts2 = torch.stack([pts, pts + 0.01])
    mask2 = torch.stack([mask, mask.clone()])
    mask2[1, -2:] = False
    init = torch.stack([gt[0], gt[0]])
    init[1, :3] += 0.01
    res = track(model, pts2, mask2, init_pose=init)
    assert res.pose.shape == (2, 10, 27) and res.keypoints.shape == (2, 10, 21, 3)
    assert res.empty[1, -2:].all() and not res.empty[0].any()
    assert torch.equal(res.pose[1, -1], res.pose[1, -3])
    err = (res.keypoints[0] - model.keypoints(gt)).norm(dim=-1).mean()
    assert err < 0.002
    single = track(model, pts[None], mask[None], init_pose=gt[:1])
    assert torch.allclose(single.pose[0], res.pose[0], atol=1e-6)


def test_track_from_keypoints(model):
    gt = motions.wave(model, 50)[:4]
    pts, mask, _ = _frames(model, gt)
    res = track(model, pts[None], mask[None], init_keypoints=model.keypoints(gt[:1]), velocity=True)
    assert (res.keypoints[0] - model.keypoints(gt)).norm(dim=-1).mean() < 0.002
    with pytest.raises(ValueError):
        track(model, pts[None], mask[None])


@pytest.mark.slow
@pytest.mark.parametrize("method", ["exact", "paper"])
def test_wave_end_to_end(method):
    model = HandModel()
    gt = motions.wave(model, 50)
    pts, mask, _ = _frames(model, gt, 0.003)
    # each method with its protocol: the paper's warm start (previous estimate) for the paper's M-step
    cfg = ECMConfig(method=method)
    res = track(model, pts[None], mask[None], init_pose=gt[:1], config=cfg, velocity=method == "exact")
    err = (res.keypoints[0] - model.keypoints(gt)).norm(dim=-1).mean(-1)
    assert err.mean() < (0.002 if method == "exact" else 0.003)
    assert err.max() < 0.005
