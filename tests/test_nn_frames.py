"""torchhand.nn.frames: the principal-axes canonical frame of a point cloud."""

import pytest
import torch
from torch.autograd import gradcheck

from torchhand import HandModel, so3
from torchhand.errors import DTypeError, ShapeError
from torchhand.nn import axis_flips, canonical_frame, from_canonical, to_canonical


def _rotations(*shape, seed, dtype=torch.float64):
    return so3.exp(torch.randn(*shape, 3, generator=torch.Generator().manual_seed(seed), dtype=dtype) * 2)


def _clouds(*lead, n=64, seed=0, dtype=torch.float64):
    """Skewed clouds (cubed uniform coordinates) with distinct spreads (9, 5, 2 cm), in random poses."""
    g = torch.Generator().manual_seed(seed)
    local = torch.rand(*lead, n, 3, generator=g, dtype=dtype) ** 3 * torch.tensor([0.09, 0.05, 0.02], dtype=dtype)
    R = _rotations(*lead, seed=seed + 1, dtype=dtype)
    return local @ R.transpose(-1, -2) + torch.randn(*lead, 1, 3, generator=g, dtype=dtype) * 0.2


def _full(points):
    return torch.ones(points.shape[:-1], dtype=torch.bool)


def test_the_frame_is_a_rotation_with_descending_variances_and_positive_third_moments():
    pts = _clouds(20)
    mu, A = canonical_frame(pts, _full(pts))
    assert mu.shape == (20, 3) and A.shape == (20, 3, 3)
    assert torch.allclose(A.transpose(-1, -2) @ A, torch.eye(3, dtype=A.dtype).expand(20, 3, 3), atol=1e-12)
    assert torch.allclose(torch.linalg.det(A), torch.ones(20, dtype=A.dtype), atol=1e-12)
    assert torch.allclose(mu, pts.mean(1), atol=1e-15)
    q = to_canonical(pts, mu, A)
    assert torch.allclose(q.mean(1), torch.zeros(20, 3, dtype=q.dtype), atol=1e-15)
    var = q.pow(2).mean(1)
    assert bool((var[:, 0] > var[:, 1]).all() and (var[:, 1] > var[:, 2]).all())
    cov = q.transpose(1, 2) @ q / q.shape[1]  # diagonal in the principal axes
    assert torch.allclose(cov - torch.diag_embed(var), torch.zeros_like(cov), atol=1e-15)
    assert bool((q[..., :2].pow(3).sum(1) > 0).all())  # the sign convention


def test_a_rigid_motion_moves_the_frame_with_the_cloud():
    pts = _clouds(8, seed=3)
    mask = _full(pts)
    mu, A = canonical_frame(pts, mask)
    R = _rotations(8, seed=5)
    t = torch.randn(8, 3, generator=torch.Generator().manual_seed(6), dtype=torch.float64)
    moved = pts @ R.transpose(-1, -2) + t[:, None]
    mu2, A2 = canonical_frame(moved, mask)
    assert torch.allclose(mu2, (R @ mu[..., None])[..., 0] + t, atol=1e-12)
    assert torch.allclose(A2, R @ A, atol=1e-9)
    assert torch.allclose(to_canonical(moved, mu2, A2), to_canonical(pts, mu, A), atol=1e-10)
    # a reflection is no rigid motion: the right-hand rule flips the third axis relative to the cloud
    M = torch.diag(torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64))
    _, A3 = canonical_frame(pts @ M, mask)
    assert torch.allclose(A3[..., :2], (M @ A)[..., :2], atol=1e-9)
    assert torch.allclose(A3[..., 2], -(M @ A)[..., 2], atol=1e-9)


def test_hand_keypoints_in_float32_follow_the_cloud():
    model = HandModel()
    pose = model.random_pose(3, generator=torch.Generator().manual_seed(0))
    kp = model.keypoints(pose)
    pts = torch.cat([kp, kp[:, :5] * 0.5], 1)
    mask = _full(pts)
    mu, A = canonical_frame(pts, mask)
    assert mu.dtype == A.dtype == torch.float32
    R, t = _rotations(3, seed=1, dtype=torch.float32), torch.tensor([0.1, -0.2, 0.3])
    moved = pts @ R.transpose(-1, -2) + t
    mu2, A2 = canonical_frame(moved, mask)
    assert torch.allclose(to_canonical(moved, mu2, A2), to_canonical(pts, mu, A), atol=1e-5)


def test_masked_points_are_ignored_whatever_their_values():
    pts = _clouds(4, n=40, seed=7)
    mu, A = canonical_frame(pts, _full(pts))
    junk = torch.full((4, 6, 3), 9.0, dtype=pts.dtype)
    junk[0, 0] = float("nan")
    junk[1, 1] = float("inf")
    padded = torch.cat([pts, junk], 1)
    mask = torch.cat([_full(pts), torch.zeros(4, 6, dtype=torch.bool)], 1)
    mu2, A2 = canonical_frame(padded, mask)
    assert torch.allclose(mu2, mu, atol=1e-14) and torch.allclose(A2, A, atol=1e-12)
    # masking points in the middle of a cloud equals dropping them
    keep = torch.ones(40, dtype=torch.bool)
    keep[::3] = False
    mu3, A3 = canonical_frame(pts, keep.expand(4, 40))
    mu4, A4 = canonical_frame(pts[:, keep], _full(pts[:, keep]))
    assert torch.allclose(mu3, mu4, atol=1e-14) and torch.allclose(A3, A4, atol=1e-12)
    # the gradient does not reach the padding, and stays finite
    padded.requires_grad_()
    m, a = canonical_frame(padded, mask)
    (m.sum() + (a * torch.arange(9.0, dtype=a.dtype).reshape(3, 3)).sum()).backward()
    assert torch.isfinite(padded.grad).all() and bool((padded.grad[:, 40:] == 0).all())


def test_a_cloud_without_valid_points_gives_a_finite_frame():
    pts = _clouds(2, n=5)
    mu, A = canonical_frame(pts, torch.zeros(2, 5, dtype=torch.bool))
    assert torch.equal(mu, torch.zeros(2, 3, dtype=pts.dtype))
    assert torch.allclose(torch.linalg.det(A), torch.ones(2, dtype=A.dtype))


def test_leading_dims_and_batched_equals_singles():
    pts = _clouds(2, 3, n=30, seed=9)
    mask = torch.rand(2, 3, 30, generator=torch.Generator().manual_seed(10)) < 0.8
    mu, A = canonical_frame(pts, mask)
    assert mu.shape == (2, 3, 3) and A.shape == (2, 3, 3, 3)
    for i in range(2):
        for j in range(3):
            m1, a1 = canonical_frame(pts[i, j], mask[i, j])  # one cloud, no leading dims
            assert torch.allclose(mu[i, j], m1, atol=1e-14) and torch.allclose(A[i, j], a1, atol=1e-12)
    q = to_canonical(pts, mu, A)
    assert q.shape == pts.shape
    assert torch.allclose(from_canonical(q, mu, A), pts, atol=1e-14)


def test_gradcheck():
    pts = _clouds(2, n=12, seed=11).requires_grad_()
    mask = _full(pts)
    mask[1, -2:] = False
    assert gradcheck(lambda p: canonical_frame(p, mask), (pts,))
    mu, A = (x.detach().requires_grad_() for x in canonical_frame(pts.detach(), mask))
    assert gradcheck(to_canonical, (pts, mu, A))


def test_axis_flips_are_the_four_sign_choices():
    F = axis_flips(dtype=torch.float64)
    assert F.shape == (4, 3, 3) and F.dtype == torch.float64
    assert torch.equal(F[0], torch.eye(3, dtype=torch.float64))
    assert torch.equal(torch.linalg.det(F), torch.ones(4, dtype=torch.float64))
    signs = {tuple(torch.diagonal(f).tolist()) for f in F}
    assert signs == {(1, 1, 1), (1, -1, -1), (-1, 1, -1), (-1, -1, 1)}
    # a cloud turned by F in its canonical frame keeps its axes as lines: its frame is A F
    pts = _clouds(4, seed=12)
    mu, A = canonical_frame(pts, _full(pts))
    for f in F:
        turned = from_canonical(to_canonical(pts, mu, A) @ f.T, mu, A)
        mu2, A2 = canonical_frame(turned, _full(pts))
        assert torch.allclose(A2, A @ f, atol=1e-9) and torch.allclose(mu2, mu, atol=1e-12)
    assert axis_flips().dtype == torch.get_default_dtype()


def test_bad_input_is_a_typed_error():
    pts = _clouds(2, n=5)
    with pytest.raises(ShapeError, match="points"):
        canonical_frame(pts[..., :2], _full(pts))
    with pytest.raises(ShapeError, match="mask"):
        canonical_frame(pts, torch.ones(2, 4, dtype=torch.bool))
    with pytest.raises(DTypeError, match="mask"):
        canonical_frame(pts, torch.ones(2, 5))
    with pytest.raises(DTypeError, match="points"):
        canonical_frame(pts.long(), _full(pts))
    with pytest.raises(ShapeError, match="A"):
        to_canonical(pts, torch.zeros(2, 3, dtype=pts.dtype), torch.zeros(2, 3, dtype=pts.dtype))
