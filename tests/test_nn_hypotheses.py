"""torchhand.nn.hypotheses: per-hypothesis losses and the winner-takes-all loss, against naive loops."""

import pytest
import torch
from torch.autograd import gradcheck

from torchhand import HandModel, so3
from torchhand.errors import ShapeError, TorchhandError
from torchhand.layout import JOINTS
from torchhand.nn import (
    HEAD_OUTPUTS,
    PoseHypotheses,
    best_hypothesis,
    decode_pose,
    hypothesis_keypoint_error,
    hypothesis_keypoints,
    hypothesis_nll,
    mixture_nll,
    winner_takes_all,
)


def _randn(*shape, seed=0, dtype=torch.float32):
    return torch.randn(*shape, generator=torch.Generator().manual_seed(seed), dtype=dtype)


def _hypotheses(model, *lead, seed=0):
    """Random hypotheses near the hand's rest pose: rotations up to about 1 rad, centres within 1 cm."""
    dtype = model.lower.dtype
    raw = _randn(*lead, HEAD_OUTPUTS, seed=seed, dtype=dtype)
    hyp = decode_pose(raw, model.lower[JOINTS], model.upper[JOINTS], translation_scale=0.01)
    R = so3.exp(_randn(*lead, 3, seed=seed + 1, dtype=dtype) * 0.5)
    return PoseHypotheses(R, hyp.t, hyp.joints)


def _voxels(model, B, seed=0):
    """Voxels (as hand keypoints and points between them, with padding) of B random poses."""
    g = torch.Generator().manual_seed(seed)
    pose = model.random_pose(B, generator=g)
    kp = model.keypoints(pose)
    pts = torch.cat([kp, (kp[:, 1:] + kp[:, :-1]) / 2, torch.zeros(B, 3, 3, dtype=kp.dtype)], 1)
    mask = torch.ones(pts.shape[:2], dtype=torch.bool)
    mask[:, -3:] = False
    mask[0, :5] = False
    return pts, mask, kp


def test_winner_takes_all_equals_a_naive_min_over_a_loop():
    losses = _randn(7, 4, seed=1, dtype=torch.float64).exp()
    per_sample = []
    for row in losses:
        best = row[0]
        for v in row[1:]:
            best = v if v < best else best
        per_sample.append(best + 0.1 * sum(row) / len(row))
    naive = torch.stack(per_sample)
    assert torch.allclose(winner_takes_all(losses, relax=0.1, reduction="none"), naive, atol=1e-14)
    assert torch.allclose(winner_takes_all(losses, relax=0.1), naive.mean(), atol=1e-14)
    assert torch.allclose(winner_takes_all(losses, relax=0.1, reduction="sum"), naive.sum(), atol=1e-14)
    assert torch.equal(best_hypothesis(losses), torch.tensor([int(torch.argmin(r)) for r in losses]))
    # the gradient: the winner gets (1 + relax / H) / B, every other hypothesis relax / (H B)
    x = losses.clone().requires_grad_()
    winner_takes_all(x, relax=0.1).backward()
    expect = torch.full_like(losses, 0.1 / 4 / 7)
    expect[torch.arange(7), best_hypothesis(losses)] += 1 / 7
    assert torch.allclose(x.grad, expect, atol=1e-15)
    # leading dims
    many = _randn(2, 3, 5, seed=2, dtype=torch.float64)
    assert winner_takes_all(many, reduction="none").shape == (2, 3) and best_hypothesis(many).shape == (2, 3)
    assert torch.allclose(winner_takes_all(many), winner_takes_all(many.reshape(6, 5)))
    assert torch.equal(winner_takes_all(losses, relax=0.0, reduction="none"), losses.amin(1))


def test_keypoint_error_equals_a_loop_over_world_poses():
    model = HandModel()
    hyp = _hypotheses(model, 3, 4, seed=3)
    target = _voxels(model, 3, seed=4)[2]
    err = hypothesis_keypoint_error(model, hyp, target)
    assert err.shape == (3, 4)
    kp = hypothesis_keypoints(model, hyp)
    assert kp.shape == (3, 4, 21, 3)
    for b in range(3):
        for h in range(4):
            one = PoseHypotheses(hyp.R[b, h], hyp.t[b, h], hyp.joints[b, h])
            world = model.keypoints(one.world_pose()[None])[0]
            assert torch.allclose(kp[b, h], world, atol=1e-6)
            assert torch.allclose(err[b, h], (world - target[b]).norm(dim=-1).mean(), atol=1e-6)


def test_nll_equals_a_loop_of_single_frames_and_the_world_pose_nll():
    model = HandModel(dtype=torch.float64)
    points, mask, _ = _voxels(model, 3, seed=5)
    hyp = _hypotheses(model, 3, 2, seed=6)
    nll = hypothesis_nll(model, hyp, points, mask, extra_variance=1e-5)
    assert nll.shape == (3, 2) and nll.dtype == torch.float64
    rigid = hypothesis_nll(model, hyp, points, mask, outliers=False)
    for b in range(3):
        n = int(mask[b].sum())
        for h in range(2):
            R, t = hyp.R[b, h], hyp.t[b, h]
            local = (points[b] - t) @ R  # R^T (q - t), row by row
            one = PoseHypotheses(R, t, hyp.joints[b, h])
            ref = mixture_nll(model, one.local_pose(), local, mask[b], extra_variance=1e-5) / n
            assert torch.allclose(nll[b, h], ref, rtol=1e-12)
            # without the outlier component (whose box is axis-aligned) the loss is the world pose's own NLL
            world = mixture_nll(model, one.world_pose(), points[b], mask[b], outliers=False) / n
            assert torch.allclose(rigid[b, h], world, rtol=1e-9)
    # leading dims: (1, 3) samples
    many = PoseHypotheses(hyp.R[None], hyp.t[None], hyp.joints[None])
    got = hypothesis_nll(model, many, points[None], mask[None], extra_variance=1e-5)
    assert torch.allclose(got[0], nll, rtol=1e-12)
    # a sample without valid voxels gives 0
    empty = hypothesis_nll(model, hyp, points, torch.zeros_like(mask))
    assert torch.equal(empty, torch.zeros(3, 2, dtype=torch.float64))


def test_gradcheck(model64):
    points, mask, target = _voxels(model64, 2, seed=7)
    lower, upper = model64.lower[JOINTS], model64.upper[JOINTS]
    raw = (_randn(2, 2, HEAD_OUTPUTS, seed=8, dtype=torch.float64) * 0.3).requires_grad_()

    def losses(x):
        hyp = decode_pose(x, lower, upper, translation_scale=0.01)
        # the box density: under the diffuse default two hypotheses off the voxels tie (the background explains all)
        # and winner-takes-all jumps between them
        per = hypothesis_nll(model64, hyp, points, mask, extra_variance=1e-5, outlier_density="box")
        return winner_takes_all(per, reduction="none"), hypothesis_keypoint_error(model64, hyp, target)

    assert gradcheck(losses, (raw,), fast_mode=True)


def test_bad_input_is_a_typed_error():
    model = HandModel()
    hyp = _hypotheses(model, 3, 2)
    points, mask, target = _voxels(model, 3)
    with pytest.raises(ShapeError, match="points"):
        hypothesis_nll(model, hyp, points[:2], mask[:2])
    with pytest.raises(ShapeError, match="mask"):
        hypothesis_nll(model, hyp, points, mask[:, :-1])
    with pytest.raises(ShapeError, match="keypoints"):
        hypothesis_keypoint_error(model, hyp, target[:2])
    with pytest.raises(ShapeError, match="keypoints"):
        hypothesis_keypoint_error(model, hyp, target[..., :20, :])
    with pytest.raises(TorchhandError, match="reduction"):
        winner_takes_all(torch.ones(3, 2), reduction="max")
    with pytest.raises(ShapeError, match="losses"):
        winner_takes_all(torch.tensor(1.0))
    with pytest.raises(TorchhandError, match="PoseHypotheses"):
        hypothesis_keypoints(model, (hyp.R, hyp.t, hyp.joints))
