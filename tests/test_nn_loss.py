"""mixture_nll and MixtureLoss: the estimator's mixture model, batched, masked, differentiable twice."""

import pytest
import torch
from torch.autograd import gradcheck, gradgradcheck

from torchhand.errors import DTypeError, ShapeError, TorchhandError
from torchhand.estimate.likelihood import initial_log_weights
from torchhand.estimate.mixture import e_step, outlier_log_density
from torchhand.hand.model import HandModel
from torchhand.nn.loss import MixtureLoss, mixture_loglik, mixture_nll

from .conftest import fill_frames, random_poses


def _frames(model, n=2, seed=0, keep=None, jitter=0.0):
    """Voxels of ``n`` random poses (optionally ``keep`` sampled voxels per frame and jittered) and the poses."""
    pose = random_poses(model, n, seed=seed, rot=0.5, trans=0.02)
    points, mask, _ = fill_frames(model, pose, 0.006)
    g = torch.Generator().manual_seed(seed)
    if keep is not None:
        idx = torch.randperm(points.shape[1], generator=g)[:keep]
        points, mask = points[:, idx], mask[:, idx]
        mask = mask.clone()
        mask[:, 0] = True  # at least one voxel (the padding rows hold zeros)
    if jitter:  # breaks the lattice's ties in the bounding box (where the box density has a kink)
        points = points + jitter * torch.randn(points.shape, generator=g, dtype=torch.float64).to(points.dtype)
    return pose, points, mask


def _e_step_loglik(model, pose, points, mask, log_weights):
    """The estimator's E-step log-likelihood with the precisions from the model's eigen-decomposition."""
    st = model.state(pose)
    Q = st.T_world_segment[..., :3, :3] @ model.segment_axes_local
    lam = model.segment_variances
    P = Q @ torch.diag_embed(1.0 / lam) @ Q.transpose(-1, -2)
    logdet = lam.log().sum(-1).expand(pose.shape[0], -1)
    return e_step(points, mask, st.means, P, logdet, log_weights, outlier_log_density(points, mask))[1]


def test_equals_the_estimators_e_step(model64):
    pose, points, mask = _frames(model64, 3)
    lw = initial_log_weights(model64, 3, True)
    expected = _e_step_loglik(model64, pose + 0.01, points, mask, lw)
    got = -mixture_nll(model64, pose + 0.01, points, mask, log_weights=lw, outlier_density="box")
    torch.testing.assert_close(got, expected, rtol=1e-10, atol=1e-8)
    assert torch.equal(
        mixture_nll(model64, pose, points, mask), mixture_nll(model64, pose, points, mask, log_weights=lw)
    )


def test_shapes_batch_dims_and_per_voxel(model64):
    pose, points, mask = _frames(model64, 4, keep=200)
    flat = mixture_nll(model64, pose, points, mask)
    assert flat.shape == (4,) and flat.dtype == torch.float64
    nested = mixture_nll(model64, pose.reshape(2, 2, 27), points.reshape(2, 2, -1, 3), mask.reshape(2, 2, -1))
    torch.testing.assert_close(nested.reshape(4), flat, rtol=1e-12, atol=1e-9)
    ll = mixture_loglik(model64, pose, points, mask)
    assert ll.shape == mask.shape and torch.all(ll[~mask] == 0)
    torch.testing.assert_close(-ll.sum(-1), flat)
    loop = torch.stack([mixture_nll(model64, pose[i : i + 1], points[i : i + 1], mask[i : i + 1])[0] for i in range(4)])
    torch.testing.assert_close(loop, flat, rtol=1e-12, atol=1e-9)


def test_padding_changes_nothing_and_empty_frames_cost_nothing(model64):
    pose, points, mask = _frames(model64, 2)
    base = mixture_nll(model64, pose, points, mask)
    garbage = torch.full((2, 7, 3), 5.0, dtype=torch.float64)
    padded = mixture_nll(
        model64, pose, torch.cat([points, garbage], 1), torch.cat([mask, torch.zeros(2, 7, dtype=torch.bool)], 1)
    )
    torch.testing.assert_close(padded, base, rtol=1e-12, atol=1e-9)
    empty = torch.zeros_like(mask)
    empty[0] = mask[0]
    out = mixture_nll(model64, pose, points, empty)
    assert out[1] == 0 and torch.isfinite(out).all()


def test_centring_keeps_the_value_and_the_loss_is_lowest_near_the_truth(model64):
    pose, points, mask = _frames(model64, 2)
    a = mixture_nll(model64, pose, points, mask, centre=True)
    b = mixture_nll(model64, pose, points, mask, centre=False)
    torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-7)
    assert torch.all(mixture_nll(model64, model64.clamp(pose + 0.1), points, mask) > a)


def test_float32_close_to_float64_far_from_the_origin(model32, model64):
    pose, points, mask = _frames(model64, 2)
    pose = pose.clone()
    pose[:, :3] += 20.0  # 20 m away: centring keeps the float32 quadratic forms accurate
    points = points + 20.0
    ref = mixture_nll(model64, pose, points, mask)
    got = mixture_nll(model32, pose.float(), points.float(), mask)
    torch.testing.assert_close(got.double(), ref, rtol=1e-3, atol=0.0)


def test_options_outliers_occupied_and_extra_variance(model64):
    pose, points, mask = _frames(model64, 2)
    no_out = mixture_nll(model64, pose, points, mask, outliers=False)
    assert no_out.shape == (2,) and torch.isfinite(no_out).all()
    occ = mixture_nll(model64, pose, points, mask, outlier_density="occupied", voxel_size=0.006)
    occ_est = mixture_nll(model64, pose, points, mask, outlier_density="occupied")
    torch.testing.assert_close(occ, occ_est, rtol=1e-6, atol=1e-6)  # the estimated spacing of a 6 mm lattice
    far = pose.clone()
    far[:, :3] += 0.015  # 15 mm off: blurred segments explain the voxels better
    blurred = mixture_nll(model64, far, points, mask, extra_variance=1e-4)
    sharp = mixture_nll(model64, far, points, mask)
    assert torch.all(blurred < sharp)


def test_gradcheck_points_and_pose(model64):
    pose, points, mask = _frames(model64, 2, keep=10, jitter=1e-3)
    mask[1, 7:] = False
    pose = model64.clamp(pose + 0.02)
    # the box density: the diffuse default's voxel size is estimated from the detached points (a constant of the
    # data, so finite differences in the points see it move); with it given, the pose's gradient is checked too
    box = {"outlier_density": "box"}
    assert gradcheck(
        lambda x: mixture_nll(model64, pose, x, mask, **box), (points.clone().requires_grad_(),), fast_mode=True
    )
    assert gradcheck(
        lambda p: mixture_nll(model64, p, points, mask, **box), (pose.clone().requires_grad_(),), fast_mode=True
    )
    fixed = {"voxel_size": 0.006}
    assert gradcheck(
        lambda p: mixture_nll(model64, p, points, mask, **fixed), (pose.clone().requires_grad_(),), fast_mode=True
    )


def test_gradgradcheck_points_and_pose(model64):
    pose, points, mask = _frames(model64, 1, keep=8, jitter=1e-3)
    pose = model64.clamp(pose + 0.02)
    x = points.clone().requires_grad_()
    assert gradgradcheck(lambda x: mixture_nll(model64, pose, x, mask, outlier_density="box"), (x,), fast_mode=True)
    p = pose.clone().requires_grad_()
    assert gradgradcheck(lambda p: mixture_nll(model64, p, points, mask), (p,), fast_mode=True)


def test_backward_through_a_training_step_and_no_inplace_error(model32):
    """The failure of issue 11: backward through the loss raised an in-place error; here it trains."""
    pose, points, mask = _frames(model32, 2)
    delta = torch.zeros(2, 27)
    delta[:, 6:] = 0.1
    delta.requires_grad_()
    opt = torch.optim.Adam([delta], lr=2e-3)
    losses = []
    for _ in range(5):
        loss = mixture_nll(model32, pose + delta, points, mask).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert torch.isfinite(delta.grad).all() and delta.grad.abs().sum() > 0
    assert losses[-1] < losses[0]


def test_mixture_loss_module(model64):
    pose, points, mask = _frames(model64, 3)
    per = mixture_nll(model64, pose, points, mask)
    assert torch.allclose(MixtureLoss(model64)(pose, points, mask), per.mean())
    assert torch.allclose(MixtureLoss(model64, reduction="sum")(pose, points, mask), per.sum())
    pv = MixtureLoss(model64, reduction="none", per_voxel=True)(pose, points, mask)
    torch.testing.assert_close(pv, per / mask.sum(-1))
    loss = MixtureLoss(model64, reduction="none", extra_variance=1e-4)
    torch.testing.assert_close(loss(pose, points, mask), mixture_nll(model64, pose, points, mask, extra_variance=1e-4))
    moved = MixtureLoss().to(torch.float64)
    assert moved.model.dtype == torch.float64
    with pytest.raises(TorchhandError, match="reduction"):
        MixtureLoss(model64, reduction="max")


def test_bad_input(model64, model32):
    pose, points, mask = _frames(model64, 2, keep=20)
    with pytest.raises(ShapeError, match="pose"):
        mixture_nll(model64, pose[:, :26], points, mask)
    with pytest.raises(ShapeError, match="leading dims"):
        mixture_nll(model64, pose[:1], points, mask)
    with pytest.raises(ShapeError, match="mask"):
        mixture_nll(model64, pose, points, mask[:, :5])
    with pytest.raises(DTypeError, match="mask"):
        mixture_nll(model64, pose, points, mask.double())
    with pytest.raises(DTypeError, match="float64 like the model"):
        mixture_nll(model64, pose.float(), points, mask)
    with pytest.raises(DTypeError, match="float32 like the model"):
        mixture_nll(model32, pose.float(), points, mask)
    with pytest.raises(ShapeError, match="log_weights"):
        mixture_nll(model64, pose, points, mask, log_weights=torch.zeros(2, 5, dtype=torch.float64))
    with pytest.raises(ShapeError, match="16 components|17 components"):
        mixture_nll(model64, pose, points, mask, log_weights=torch.zeros(2, 17, dtype=torch.float64), outliers=False)
    with pytest.raises(TorchhandError, match="outlier_density"):
        mixture_nll(model64, pose, points, mask, outlier_density="uniform")
    with pytest.raises(TorchhandError, match="extra_variance"):
        mixture_nll(model64, pose, points, mask, extra_variance=-1.0)
    with pytest.raises(TorchhandError, match="HandModel"):
        mixture_nll("hand", pose, points, mask)


def test_gradcheck_and_gradgradcheck_in_the_learnable_shape():
    model = HandModel(dtype=torch.float64, learnable_shape=True)
    pose, points, mask = _frames(model, 1, keep=10, jitter=1e-3)
    pose = pose.detach()
    base = model.shape_vector.detach().clone()

    def loss(v):  # the loss as a function of the shape vector (substituted for the parameter)
        return torch.func.functional_call(_LossOf(model, pose, points, mask), {"model.shape_vector": v}, ())

    v = base.clone().requires_grad_()
    assert not torch.equal(loss(base), loss(base * 1.01))  # the substitution reaches the loss
    assert gradcheck(loss, (v,), fast_mode=True)
    assert gradgradcheck(loss, (v,), fast_mode=True)
    (g,) = torch.autograd.grad(mixture_nll(model, pose, points, mask).sum(), model.shape_vector)
    assert torch.isfinite(g).all() and g.abs().sum() > 0


class _LossOf(torch.nn.Module):
    def __init__(self, model, pose, points, mask):
        super().__init__()
        self.model, self.pose, self.points, self.mask = model, pose, points, mask

    def forward(self):
        return mixture_nll(self.model, self.pose, self.points, self.mask)
