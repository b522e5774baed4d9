"""torchhand.nn.heads: the pose head (6D palm rotation, palm centre, joint angles within the limits)."""

import pytest
import torch
from torch.autograd import gradcheck

from torchhand import HandModel, so3
from torchhand.errors import DTypeError, ShapeError, TorchhandError
from torchhand.layout import JOINTS
from torchhand.nn import (
    HEAD_OUTPUTS,
    PoseHead,
    PoseHypotheses,
    axis_flips,
    bounded_joints,
    bounded_logits,
    decode_pose,
    hypothesis_keypoints,
)


@pytest.fixture(scope="module")
def model():
    return HandModel()


def _limits(model, dtype=torch.float32):
    return model.lower[JOINTS].to(dtype), model.upper[JOINTS].to(dtype)


def _randn(*shape, seed=0, dtype=torch.float32):
    return torch.randn(*shape, generator=torch.Generator().manual_seed(seed), dtype=dtype)


def test_bounded_joints_stay_within_the_limits_with_finite_gradients(model):
    lower, upper = _limits(model)
    logits = torch.cat([_randn(50, 21) * 20, torch.full((1, 21), 1e4), torch.full((1, 21), -1e4)])
    logits = torch.cat([logits, torch.tensor([float("inf"), -float("inf")]).repeat(11)[None, :21]]).requires_grad_()
    q = bounded_joints(logits, lower, upper)
    assert bool(((q >= lower) & (q <= upper)).all())
    assert torch.equal(q[50], upper) and torch.equal(q[51], lower)  # saturated: exactly at the limits
    q.sum().backward()
    assert torch.isfinite(logits.grad).all()
    assert torch.allclose(bounded_joints(torch.zeros(21), lower, upper), (lower + upper) / 2)
    # the inverse, where not clamped by the margin
    inside = lower + (upper - lower) * torch.rand(8, 21, generator=torch.Generator().manual_seed(1)).clamp(0.05, 0.95)
    assert torch.allclose(bounded_joints(bounded_logits(inside, lower, upper), lower, upper), inside, atol=1e-5)
    u = (bounded_joints(bounded_logits(torch.stack([lower, upper]), lower, upper), lower, upper) - lower) / (
        upper - lower
    )
    assert torch.allclose(u, torch.tensor([[0.02], [0.98]]).expand(2, 21), atol=1e-5)


def test_decode_pose_shapes_leading_dims_and_batched_equals_singles(model):
    lower, upper = _limits(model)
    raw = _randn(2, 3, 4, HEAD_OUTPUTS, seed=2) * 3
    hyp = decode_pose(raw, lower, upper, translation_scale=0.1)
    assert hyp.R.shape == (2, 3, 4, 3, 3) and hyp.t.shape == (2, 3, 4, 3) and hyp.joints.shape == (2, 3, 4, 21)
    assert torch.allclose(torch.linalg.det(hyp.R), torch.ones(2, 3, 4), atol=1e-5)
    assert torch.allclose(hyp.t, raw[..., 6:9] * 0.1)
    for v, R, t, q in zip(
        raw.reshape(-1, 30), hyp.R.reshape(-1, 3, 3), hyp.t.reshape(-1, 3), hyp.joints.reshape(-1, 21)
    ):
        one = decode_pose(v, lower, upper, translation_scale=0.1)
        assert torch.allclose(one.R, R) and torch.allclose(one.t, t) and torch.allclose(one.joints, q)


def test_the_head_always_predicts_a_hand_within_its_limits(model):
    head = PoseHead(model, 16, hypotheses=3)
    features = torch.cat([_randn(32, 16, seed=3), _randn(8, 16, seed=4) * 1e4]).requires_grad_()
    hyp = head(features)
    assert hyp.joints.shape == (40, 3, 21) and hyp.R.shape == (40, 3, 3, 3) and hyp.t.shape == (40, 3, 3)
    assert bool(((hyp.joints >= model.lower[JOINTS]) & (hyp.joints <= model.upper[JOINTS])).all())
    assert torch.allclose(hyp.R.transpose(-1, -2) @ hyp.R, torch.eye(3).expand(40, 3, 3, 3), atol=1e-5)
    (hyp.joints.sum() + hyp.R.sum() + hyp.t.sum()).backward()
    assert torch.isfinite(features.grad).all() and torch.isfinite(head.linear.weight.grad).all()
    assert head(_randn(5, 2, 16)).joints.shape == (5, 2, 3, 21)  # leading dims


def test_the_untrained_head_starts_where_asked(model):
    g = torch.Generator().manual_seed(5)
    lower, upper = _limits(model)
    start = lower + (upper - lower) * torch.rand(21, generator=g).clamp(0.1, 0.9)
    R0 = axis_flips() @ so3.exp(torch.tensor([0.3, -0.2, 1.0]))
    head = PoseHead(model, 8, hypotheses=4, start_joints=start, start_rotations=R0)
    with torch.no_grad():
        head.linear.weight.zero_()
        hyp = head(_randn(3, 8, seed=6))
    assert torch.allclose(hyp.joints, start.expand(3, 4, 21), atol=1e-5)
    assert torch.allclose(hyp.R, R0.expand(3, 4, 3, 3), atol=1e-6)
    assert torch.equal(hyp.t, torch.zeros(3, 4, 3))
    # defaults: the middle of the limits, the identity; and the start weights are small, so the start holds nearly
    plain = PoseHead(model, 8, hypotheses=2)
    hyp = plain(_randn(3, 8, seed=7))
    assert torch.allclose(hyp.joints, ((lower + upper) / 2).expand(3, 2, 21), atol=0.05)
    assert torch.allclose(hyp.R, torch.eye(3).expand(3, 2, 3, 3), atol=0.05)


def test_buffers_come_from_the_model_and_follow_to(model):
    head = PoseHead(model, 4)
    assert torch.equal(head.lower, model.lower[JOINTS]) and torch.equal(head.upper, model.upper[JOINTS])
    assert head.lower.data_ptr() != model.lower.data_ptr()  # a copy, not a view of the model's limits
    assert {"lower", "upper", "linear.weight", "linear.bias"} == set(head.state_dict())
    head64 = PoseHead(model, 4).to(torch.float64)
    hyp = head64(_randn(2, 4, dtype=torch.float64))
    assert hyp.joints.dtype == hyp.R.dtype == hyp.t.dtype == head64.lower.dtype == torch.float64
    assert PoseHead(model, 4, dtype=torch.float64).lower.dtype == torch.float64


def test_select_equals_indexing_and_world_pose_places_the_keypoints(model):
    head = PoseHead(model, 8, hypotheses=4, start_rotations=axis_flips())
    with torch.no_grad():
        hyp = head(_randn(5, 8, seed=8) * 30)
    pick = torch.tensor([0, 1, 2, 3, 1])
    one = hyp.select(pick)
    i = torch.arange(5)
    assert torch.equal(one.R, hyp.R[i, pick]) and torch.equal(one.t, hyp.t[i, pick])
    assert torch.equal(one.joints, hyp.joints[i, pick])
    mu, A = _randn(5, 3, seed=9) * 0.1, so3.exp(_randn(5, 3, seed=10))
    pose = one.world_pose(mu, A)
    assert pose.shape == (5, 27)
    local = hypothesis_keypoints(model, hyp)[i, pick]  # keypoints in the working frame
    assert torch.allclose(model.keypoints(pose), mu[:, None] + local @ A.transpose(-1, -2), atol=1e-5)
    # every hypothesis at once, with the frame broadcast; without a frame, the working frame's pose
    assert torch.allclose(hyp.world_pose(mu[:, None], A[:, None])[i, pick], pose, atol=1e-6)
    assert torch.allclose(model.keypoints(one.world_pose()), local, atol=1e-5)
    assert torch.equal(one.local_pose()[:, 6:], one.joints) and torch.equal(one.local_pose()[:, :6], torch.zeros(5, 6))
    # leading dims: (2, 3) samples of 4 hypotheses
    many = PoseHypotheses(
        hyp.R[:4].reshape(2, 2, 4, 3, 3), hyp.t[:4].reshape(2, 2, 4, 3), hyp.joints[:4].reshape(2, 2, 4, 21)
    )
    sel = many.select(pick[:4].reshape(2, 2))
    assert torch.equal(sel.joints.reshape(4, 21), hyp.joints[i[:4], pick[:4]])


def test_gradcheck(model):
    lower, upper = _limits(model, torch.float64)
    raw = (_randn(3, HEAD_OUTPUTS, seed=11, dtype=torch.float64) * 0.5).requires_grad_()
    mu, A = _randn(3, 3, seed=12, dtype=torch.float64), so3.exp(_randn(3, 3, seed=13, dtype=torch.float64))

    def fn(x):
        hyp = decode_pose(x, lower, upper)
        return hyp.R, hyp.t, hyp.joints, hyp.world_pose(mu, A)

    assert gradcheck(fn, (raw,))


def test_bad_input_is_a_typed_error(model):
    lower, upper = _limits(model)
    with pytest.raises(ShapeError, match="raw"):
        decode_pose(torch.zeros(2, 29), lower, upper)
    with pytest.raises(DTypeError, match="logits"):
        bounded_joints(torch.zeros(2, 21, dtype=torch.long), lower, upper)
    with pytest.raises(ShapeError, match="features"):
        PoseHead(model, 8)(torch.zeros(2, 7))
    with pytest.raises(TorchhandError, match="hypotheses"):
        PoseHead(model, 8, hypotheses=0)
    with pytest.raises(TorchhandError, match="model"):
        PoseHead("hand", 8)
    with pytest.raises(ShapeError, match="start_rotations"):
        PoseHead(model, 8, hypotheses=2, start_rotations=axis_flips())
    with pytest.raises(ShapeError, match="start_joints"):
        PoseHead(model, 8, start_joints=torch.zeros(20))
    with pytest.raises(ShapeError, match="leading dims"):
        PoseHypotheses(torch.eye(3).expand(2, 3, 3), torch.zeros(3, 3), torch.zeros(2, 21))
    hyp = PoseHead(model, 8, hypotheses=2)(torch.zeros(3, 8))
    with pytest.raises(ShapeError, match="index"):
        hyp.select(torch.zeros(4, dtype=torch.long))
    with pytest.raises(ShapeError, match="index"):
        hyp.select(torch.zeros(3))
