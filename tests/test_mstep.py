import torch

from torchhand.estimate.mixture import Statistics
from torchhand.estimate.mstep import (
    allowed_permutations,
    clamp_eigenvalues,
    exact_m_step,
    extract_rotations,
    prior_weights,
    rotation_candidates,
    segment_shape,
)
from torchhand.hand.state import retract_pose
from torchhand.layout import JOINTS, NUM_JOINTS, NUM_PARAMS, NUM_SEGMENTS
from torchhand.so3 import exp

from .conftest import random_poses


def test_24_candidates_are_distinct_proper_rotations():
    g = torch.Generator().manual_seed(0)
    A = exp(torch.randn(5, 3, generator=g, dtype=torch.float64))
    C, perm = rotation_candidates(A)
    assert C.shape == (5, 24, 3, 3) and perm.shape == (24, 3)
    eye = torch.eye(3, dtype=torch.float64)
    assert torch.allclose(C @ C.transpose(-1, -2), eye.expand_as(C), atol=1e-12)
    assert torch.allclose(torch.linalg.det(C), torch.ones(5, 24, dtype=torch.float64), atol=1e-12)
    flat = C.reshape(5, 24, 9)
    d = torch.cdist(flat, flat)
    assert (d + torch.eye(24, dtype=torch.float64) * 10 > 1e-6).all()  # all 24 distinct


def test_clamp_eigenvalues_keeps_axes_replaces_sizes():
    g = torch.Generator().manual_seed(1)
    R = exp(torch.randn(4, 3, generator=g, dtype=torch.float64))
    cov = R @ torch.diag_embed(torch.tensor([1.0, 4.0, 9.0], dtype=torch.float64)) @ R.transpose(-1, -2)
    zeta = torch.tensor([2.0, 3.0, 5.0], dtype=torch.float64)
    Xi, A, ev = clamp_eigenvalues(cov, zeta)
    assert torch.allclose(ev, torch.tensor([1.0, 4.0, 9.0], dtype=torch.float64).expand(4, 3))
    assert torch.allclose(torch.linalg.eigvalsh(Xi), zeta.expand(4, 3))
    assert torch.allclose(Xi @ A, A * zeta, atol=1e-12)


def test_disambiguation_recovers_known_rotation(model64):
    """Eigenvectors of each true segment covariance, scrambled in order and sign: the extraction returns
    the true segment rotations when the current estimate is near them."""
    lam, U = segment_shape(model64)
    p = random_poses(model64, 3, seed=5)
    T = model64.segment_frames(p)
    R_true = T[..., :3, :3]
    covs = model64.gaussians(p)[1]
    _, A, _ = clamp_eigenvalues(covs, lam)
    g = torch.Generator().manual_seed(2)
    A = A * torch.where(torch.rand(*A.shape[:-2], 1, 3, generator=g) < 0.5, -1.0, 1.0).double()
    near = p.clone()
    near[:, JOINTS] = model64.clamp(p + 0.1 * torch.randn(3, NUM_PARAMS, generator=g, dtype=torch.float64))[:, JOINTS]
    R_near = model64.segment_frames(near)[..., :3, :3]
    allowed = allowed_permutations(lam, rotation_candidates(A[:1, :1])[1], 1.5)
    R = extract_rotations(A, U, R_near, allowed)
    # fingers: the roll about the long axis is not observable from a cylinder, so compare long axes (y) and,
    # for the palm (distinct sizes), the whole rotation
    assert torch.allclose(R[..., :, 1], R_true[..., :, 1], atol=1e-6)
    assert torch.allclose(R[:, 0], R_true[:, 0], atol=1e-6)
    # the model's rule: a finger's long axis (largest variance) must map to its y axis
    assert allowed.sum(-1)[1:].eq(8).all() and allowed.sum(-1)[0].eq(8)


def _stats_from_points(points, resp):
    counts = resp.sum(1)
    means = (resp.transpose(1, 2) @ points) / counts[..., None]
    d = points[:, None] - means[:, :, None]  # (B, K, N, 3)
    scatter = torch.einsum("bkn,bkni,bknj->bkij", resp.transpose(1, 2), d, d)
    return Statistics(counts, means, scatter)


def test_exact_m_step_gradient_matches_autograd(model64):
    """J^T r of the sum-of-squares form equals the autograd gradient of the expected complete-data
    negative log-likelihood 0.5 sum_nk r_nk (x_n - mu_k)^T P_k (x_n - mu_k)."""
    import torchhand.estimate.mstep as ms

    p = random_poses(model64, 2, seed=9)
    g = torch.Generator().manual_seed(4)
    points = torch.randn(2, 40, 3, generator=g, dtype=torch.float64) * 0.03 + p[:, None, :3]
    resp = torch.softmax(torch.randn(2, 40, NUM_SEGMENTS, generator=g, dtype=torch.float64), -1)
    stats = _stats_from_points(points, resp)
    lam, U = segment_shape(model64)
    captured = {}

    def fake_gn(fn, x0, *a, **k):
        captured["rJ"] = fn(x0)
        return x0, None

    orig = ms.gauss_newton
    ms.gauss_newton = fake_gn
    try:
        exact_m_step(model64, p, stats, p, prior_weight=0.0)
    finally:
        ms.gauss_newton = orig
    r, J = captured["rJ"]
    grad_ls = (J.transpose(-1, -2) @ r[..., None]).squeeze(-1)

    def nll(delta):
        x = retract_pose(p, delta)
        st = model64.state(x, analytical_grad=False)
        R = st.T_world_segment[..., :3, :3]
        P = R @ U @ torch.diag_embed(1 / lam) @ U.transpose(-1, -2) @ R.transpose(-1, -2)
        d = points[:, :, None] - st.means[:, None]  # (B, N, K, 3)
        q = torch.einsum("bnki,bkij,bnkj->bnk", d, P, d)
        return 0.5 * (resp * q).sum()

    delta = torch.zeros(2, NUM_PARAMS, dtype=torch.float64, requires_grad=True)
    (grad_auto,) = torch.autograd.grad(nll(delta), delta)
    assert torch.allclose(grad_ls, grad_auto, rtol=1e-7, atol=1e-7 * grad_auto.abs().max())


def test_prior_weights_support_missing_segments(model64):
    """A joint whose segment has no voxels gets the support weight for every voxel its volume share predicts
    below half; a joint of a well-supported segment only ``prior_weight``."""
    share = model64.segment_volumes / model64.segment_volumes.sum()
    counts = 1000 * share.expand(2, -1).clone()  # exactly the expected counts
    counts[1, 6] = 0.0  # frame 1: no voxels on segment 6
    counts[1, 9] = 0.3 * 1000 * share[9]  # ... and segment 9 with 30% of its share (of the original total)
    w = prior_weights(model64, counts, prior_weight=1.0, support_weight=10.0)
    assert w.shape == (2, NUM_JOINTS)
    assert torch.equal(w[0], torch.ones(NUM_JOINTS, dtype=torch.float64))
    expected = 0.5 * share * counts[1].sum()  # half the voxels the share predicts, of the frame's total
    missing = (expected - counts[1]).clamp(min=0)
    for j in range(NUM_JOINTS):
        seg = int(model64.joint_segment[j])
        if seg in (6, 9):
            assert torch.allclose(w[1, j], 1.0 + 10.0 * missing[seg], rtol=1e-12)
            assert w[1, j] > 1.0
        else:
            assert w[1, j] == 1.0
    assert {int(s) for s in model64.joint_segment} >= {6, 9}  # both segments have a joint
    # a segment with more than half its share is normal (partial views, hull bulges): no extra pull
    counts[1, 6] = 0.6 * 1000 * share[6]
    counts[1, 9] = 1000 * share[9]
    assert torch.equal(prior_weights(model64, counts, 1.0, 10.0)[1], torch.ones(NUM_JOINTS, dtype=torch.float64))
