import warnings

import pytest
import torch

from torchhand.errors import (
    DeviceError,
    DTypeError,
    ModelError,
    NonFiniteError,
    ShapeError,
    TorchhandError,
    TorchhandWarning,
)
from torchhand.hand.model import HandModel
from torchhand.hand.shape import HandShape
from torchhand.hand.state import retract_pose

from .conftest import random_poses


def test_layout(model32):
    assert len(model32.param_names) == 27 and len(model32.keypoint_names) == 21
    assert model32.param_names[:6] == ("palm_x", "palm_y", "palm_z", "palm_rx", "palm_ry", "palm_rz")
    assert model32.lower.shape == model32.upper.shape == (27,)
    assert (model32.lower[6:] < model32.upper[6:]).all()
    assert model32.rest_pose(2, 3).shape == (2, 3, 27)
    assert model32.segment_frames(model32.rest_pose(4)).shape == (4, 16, 4, 4)


def test_shapes_and_dtypes(dtype, device):
    m = HandModel(dtype=dtype).to(device)
    p = random_poses(m, 6).reshape(2, 3, 27)
    means, covs = m.gaussians(p)
    assert means.shape == (2, 3, 16, 3) and covs.shape == (2, 3, 16, 3, 3)
    assert m.keypoints(p).shape == (2, 3, 21, 3)
    k, J = m.keypoint_jacobian(p)
    assert J.shape == (2, 3, 21, 3, 27) and J.dtype == dtype and J.device.type == device.type
    Jm, Jr = m.segment_jacobians(p)
    assert Jm.shape == Jr.shape == (2, 3, 16, 3, 27)


def test_batched_equals_singles(model64):
    p = random_poses(model64, 5)
    k = model64.keypoints(p)
    means, covs = model64.gaussians(p)
    for i in range(5):
        assert torch.allclose(model64.keypoints(p[i]), k[i], atol=1e-14)
        m_i, c_i = model64.gaussians(p[i : i + 1])
        assert torch.allclose(m_i[0], means[i], atol=1e-14) and torch.allclose(c_i[0], covs[i], atol=1e-14)


def test_float32_matches_float64(model32, model64):
    p = random_poses(model64, 8)
    assert torch.allclose(model32.keypoints(p.float()).double(), model64.keypoints(p), atol=1e-6)


def test_jacobians_match_autograd(model64):
    p = random_poses(model64, 3, seed=3)
    k, Jk = model64.keypoint_jacobian(p)
    Jm, Jr = model64.segment_jacobians(p)
    for i in range(3):

        def f(d, i=i):
            st = model64.state(retract_pose(p[i : i + 1], d[None]), analytical_grad=False)
            return torch.cat([st.keypoints.reshape(-1), st.means.reshape(-1), st.T_world_segment.reshape(-1)])

        J = torch.autograd.functional.jacobian(f, torch.zeros(27, dtype=torch.float64))
        assert (J[:63].reshape(21, 3, 27) - Jk[i]).abs().max() < 1e-8
        assert (J[63:111].reshape(16, 3, 27) - Jm[i]).abs().max() < 1e-8
        # rotation: dR/dq = [w]_x R with w the angular Jacobian column
        dT = J[111:].reshape(16, 4, 4, 27)
        R = model64.segment_frames(p[i])[:, :3, :3]
        from torchhand.so3 import skew

        pred = torch.einsum("kabq,kbc->kacq", skew(Jr[i].permute(0, 2, 1)).permute(0, 2, 3, 1), R)
        assert (dT[:, :3, :3] - pred).abs().max() < 1e-8


def test_covariance_is_rotated_local_shape(model64):
    p = random_poses(model64, 2)
    T = model64.segment_frames(p)
    _, covs = model64.gaussians(p)
    R = T[..., :3, :3]
    assert torch.allclose(covs, R @ model64.segment_covariances_local @ R.transpose(-1, -2), atol=1e-15)
    ev = torch.linalg.eigvalsh(covs)
    assert torch.allclose(ev, torch.linalg.eigvalsh(model64.segment_covariances_local).expand_as(ev), atol=1e-12)


def test_clamp(model32):
    p = model32.rest_pose(3) + 10.0
    c = model32.clamp(p)
    assert torch.equal(c[:, 6:], model32.upper[6:].expand(3, 21)) and torch.equal(c[:, :6], p[:, :6])


def test_left_hand_mirrors_right():
    right, left = HandModel(dtype=torch.float64), HandModel(side="left", dtype=torch.float64)
    assert left.side == "left" and left.param_names == right.param_names
    p = random_poses(right, 4, rot=0.0, trans=0.0)
    mirror = torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64)
    assert torch.allclose(left.keypoints(p), right.keypoints(p) * mirror, atol=1e-12)
    assert torch.equal(left.lower, right.lower) and torch.equal(left.upper, right.upper)


def test_fit_keypoints_random_poses(model32):
    """256 random in-limit poses from the rest pose with the palm at the keypoints' centroid (issue #2)."""
    p = random_poses(model32, 256, seed=7, rot=0.5)
    k = model32.keypoints(p)
    init = model32.rest_pose(256)
    init[:, :3] = k.mean(1)
    fit, info = model32.fit_keypoints(k, init=init, return_info=True)
    err = (model32.keypoints(fit) - k).norm(dim=-1).mean(-1)
    assert (err < 0.5e-3).float().mean() >= 0.95
    assert ((fit[:, 6:] >= model32.lower[6:]) & (fit[:, 6:] <= model32.upper[6:])).all()


def test_fit_keypoints_batched_equals_singles(model64):
    p = random_poses(model64, 4, seed=11)
    k = model64.keypoints(p)
    fit = model64.fit_keypoints(k)
    for i in range(4):
        assert torch.allclose(model64.fit_keypoints(k[i]), fit[i], atol=1e-7)


def test_fit_keypoints_respects_limits(model64):
    p = model64.rest_pose(2)
    p[:, 6:] = model64.upper[6:] + 0.3  # out of range targets
    k = model64.state(p).keypoints  # bypass clamping on purpose
    fit = model64.fit_keypoints(k)
    assert ((fit[:, 6:] >= model64.lower[6:] - 1e-12) & (fit[:, 6:] <= model64.upper[6:] + 1e-12)).all()


def test_bad_input(model32):
    with pytest.raises(ShapeError, match=r"\(\.\.\. 27\)"):
        model32.keypoints(torch.zeros(3, 26))
    with pytest.raises(NonFiniteError):
        model32.keypoints(torch.full((27,), float("nan")))
    with pytest.raises(DTypeError):
        model32.keypoints(torch.zeros(27, dtype=torch.long))
    with pytest.raises(DTypeError):
        model32.keypoints(torch.zeros(27, dtype=torch.float64))
    with pytest.raises(ShapeError):
        model32.fit_keypoints(torch.zeros(4, 20, 3))
    with pytest.raises(NonFiniteError):
        model32.fit_keypoints(torch.full((21, 3), float("inf")))
    assert issubclass(DeviceError, ValueError) and issubclass(ModelError, TorchhandError)


@pytest.mark.gpu
def test_mismatched_device(model32):
    with pytest.raises(DeviceError):
        model32.keypoints(torch.zeros(27, device="cuda"))


def test_bad_urdf(tmp_path):
    urdf = HandShape().to_urdf()
    with pytest.raises(ModelError, match="not valid XML"):
        HandModel.from_urdf("<robot")
    with pytest.raises(ModelError, match="missing links"):
        HandModel.from_urdf(urdf.replace('name="index_distal"', 'name="index_end"'))
    with pytest.raises(ModelError, match="missing joints"):
        HandModel.from_urdf(urdf.replace('name="ring_pip"', 'name="ring_pip2"'))
    with pytest.raises(ModelError, match="cannot be read"):
        HandModel.from_urdf(tmp_path / "nope.urdf")
    path = tmp_path / "hand.urdf"
    path.write_text(urdf)
    assert HandModel.from_urdf(path).param_names == HandModel().param_names


def test_to_moves_everything(model32):
    m = HandModel().to(torch.float64)
    assert m.chain.dtype == torch.float64 and m.lower.dtype == torch.float64
    assert torch.allclose(m.keypoints(m.rest_pose()).float(), model32.keypoints(model32.rest_pose()), atol=1e-6)


def test_forward_returns_the_state_with_leading_dims(model64):
    p = random_poses(model64, 6, seed=3).reshape(2, 3, 27)
    st = model64(p, jacobians="all")
    flat = model64.state(p.reshape(6, 27), jacobians="all")
    assert st.keypoints.shape == (2, 3, 21, 3) and st.J_rotations.shape == (2, 3, 16, 3, 27)
    for name in ("T_world_segment", "means", "covariances", "keypoints", "J_means", "J_rotations", "J_keypoints"):
        torch.testing.assert_close(getattr(st, name).reshape(getattr(flat, name).shape), getattr(flat, name))
    single = model64(p[0, 0])
    assert single.keypoints.shape == (21, 3)
    torch.testing.assert_close(single.keypoints, flat.keypoints[0])


def test_state_jacobian_modes(model64):
    p = random_poses(model64, 2, seed=4)
    none, kp, seg = (model64.state(p, j) for j in ("none", "keypoints", "segments"))
    assert none.J_keypoints is None and none.J_means is None and none.covariances is not None
    assert kp.J_keypoints is not None and kp.J_means is None
    assert seg.J_means is not None and seg.J_rotations is not None and seg.covariances is None
    torch.testing.assert_close(seg.J_means, model64.state(p, "all").J_means)
    with pytest.raises(TorchhandError, match="jacobians"):
        model64.state(p, jacobians=True)


def test_value_checks_can_be_switched_off(model32):
    from torchhand.errors import value_checks, value_checks_enabled

    bad = model32.rest_pose(1)
    bad[0, 8] = float("nan")
    with pytest.raises(NonFiniteError):
        model32.state(bad)
    assert torch.isnan(model32.state(bad, check=False).keypoints).any()  # the hot-loop path: no check, no sync
    with value_checks(False):
        assert not value_checks_enabled()
        model32.keypoints(bad)
    assert value_checks_enabled()
    with pytest.raises(NonFiniteError):
        model32.keypoints(bad)
    with pytest.raises(ShapeError):  # shape checks stay on whatever the switch
        with value_checks(False):
            model32.keypoints(bad[:, :5])


def test_principal_axes_are_buffers(model64):
    lam, U = model64.segment_variances, model64.segment_axes_local
    assert lam.shape == (16, 3) and U.shape == (16, 3, 3)
    assert (lam[:, 1:] >= lam[:, :-1]).all()
    torch.testing.assert_close(torch.linalg.det(U), torch.ones(16, dtype=torch.float64))
    torch.testing.assert_close(U @ torch.diag_embed(lam) @ U.transpose(-1, -2), model64.segment_covariances_local)
    assert "segment_axes_local" in dict(model64.named_buffers())


def test_float32_to_float64_keeps_no_float32_rounding(model64):
    moved = HandModel().to(torch.float64)
    for name, buf in model64.named_buffers():
        assert torch.equal(dict(moved.named_buffers())[name], buf), name
    p = random_poses(model64, 3, seed=5)
    assert torch.equal(moved.keypoints(p), model64.keypoints(p))


def _noisy_sets(model, n, seed=0, noise=0.003):
    """Keypoints of ``n`` random in-limit poses with a random palm placement, plus Gaussian noise (m)."""
    pose = random_poses(model, n, seed=seed, rot=0.5, trans=0.1)
    g = torch.Generator().manual_seed(seed + 1)
    clean = model.keypoints(pose)
    return clean + noise * torch.randn(clean.shape, generator=g, dtype=torch.float64).to(clean.dtype)


def _rms(model, pose, keypoints):
    return ((model.keypoints(pose) - keypoints) ** 2).sum(-1).mean(-1).sqrt()


def test_fit_keypoints_noisy_sets_converge(model32):
    """Noisy keypoints (3 mm) cannot be fitted to the absolute tolerance: the fit stops on the relative cost
    decrease, converged, after a few iterations (23 on average and up to 100 before), at the residual that 100
    iterations without the relative stop reach (within 1%)."""
    k = _noisy_sets(model32, 120, seed=3)
    fit, info = model32.fit_keypoints(k, return_info=True)
    ref = model32.fit_keypoints(k, rtol=0.0, step_tol=0.0, max_iters=40)
    assert info.converged.all()
    assert info.iterations.float().mean() < 12
    rms, rms_ref = _rms(model32, fit, k), _rms(model32, ref, k)
    assert (rms <= rms_ref * 1.01 + 1e-6).all() and rms.mean() <= rms_ref.mean() * 1.001
    # keypoints of a slightly different hand: the same
    other = HandModel.from_shape(HandShape().scaled(0.93)).keypoints(random_poses(model32, 60, seed=4, trans=0.1))
    fit, info = model32.fit_keypoints(other, return_info=True)
    assert info.converged.all() and info.iterations.float().mean() < 12
    rms_ref = _rms(model32, model32.fit_keypoints(other, rtol=0.0, step_tol=0.0, max_iters=40), other)
    assert (_rms(model32, fit, other) <= rms_ref * 1.01 + 1e-6).all()


def test_fit_keypoints_exact_sets_as_before(model64):
    """Exact keypoints still stop on the absolute tolerance: the relative stop changes nothing for them."""
    k = model64.keypoints(random_poses(model64, 64, seed=5, rot=0.5, trans=0.1))
    fit, info = model64.fit_keypoints(k, return_info=True)
    old = model64.fit_keypoints(k, rtol=1e-7, step_tol=1e-9)
    assert info.converged.all() and (_rms(model64, fit, k) < 1e-5 * 3**0.5).all()  # the tolerance is per coordinate
    assert (model64.keypoints(fit) - model64.keypoints(old)).norm(dim=-1).max() < 1e-7
    fit = model64.fit_keypoints(k, tolerance=1e-9)
    assert (_rms(model64, fit, k) < 1e-8).all()  # sub-micrometre when asked


def test_fit_keypoints_far_from_the_origin(model32):
    """Keypoints 100 m away (float32) fit as the same keypoints near the origin: the same joint angles and
    rotation, the palm moved by the shift (to float32's 7.6 um there). Before, the fit ran on the far coordinates
    and its keypoints differed by up to 0.03 mm."""
    k = model32.keypoints(random_poses(model32, 32, seed=6, rot=0.5, trans=0.05))
    shift = torch.tensor([100.0, -50.0, 0.0])
    far = k + shift
    fit_far = model32.fit_keypoints(far)
    fit_near = model32.fit_keypoints(far - shift)  # the same float32 keypoints, near the origin (exact shift)
    assert torch.equal(fit_far[:, 3:], fit_near[:, 3:])
    assert torch.allclose(fit_far[:, :3], fit_near[:, :3] + shift, rtol=0, atol=8e-6)
    assert (model32.keypoints(fit_near) - k).norm(dim=-1).mean() < 1e-4


def test_fit_keypoints_scale_and_side_checks(model64):
    """Keypoints in millimetres, or of the other side's hand, are an error when most sets are; a warning with
    the count when a few are; noisy keypoints of the right hand and size pass silently."""
    k = _noisy_sets(model64, 8, seed=7)
    scale, side = model64.keypoint_scale_and_side(k)
    assert ((scale - 1).abs() < 0.1).all() and (side > 0.5).all()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        model64.fit_keypoints(k)
        model64.fit_keypoints(HandModel.from_shape(HandShape().scaled(0.85), dtype=torch.float64).keypoints(
            random_poses(model64, 8, seed=8)))  # fmt: skip
    with pytest.raises(ModelError, match=r"8 of 8 sets .* 999x its bones .* millimetres"):
        model64.fit_keypoints(k * 1000)
    mirror = torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64)
    with pytest.raises(ModelError, match=r"8 of 8 sets are the mirror image of the model's right hand.*'left'"):
        model64.fit_keypoints(k * mirror)
    # a left model takes the mirrored keypoints
    left = HandModel(side="left", dtype=torch.float64)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        fit = left.fit_keypoints(k * mirror)
    assert (_rms(left, fit, k * mirror) < 0.006).all()
    with pytest.raises(ModelError, match="mirror image of the model's left hand"):
        left.fit_keypoints(k)
    # a few bad sets: a warning that counts them, and every set is fitted
    bad = k.clone()
    bad[2] *= 1000
    bad[5] *= mirror
    with pytest.warns(TorchhandWarning, match="1 of 8 sets") as record:
        fit = model64.fit_keypoints(bad)
    assert len(record) == 2 and fit.shape == (8, 27) and torch.isfinite(fit).all()
    # value checks off: no check
    from torchhand.errors import value_checks

    with value_checks(False):
        model64.fit_keypoints(k * 1000, max_iters=2)
