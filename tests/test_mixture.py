import math

import torch

from torchhand.estimate.mixture import (
    e_step,
    e_step_kn,
    log_gaussians,
    log_gaussians_kn,
    outlier_log_density,
    sufficient_statistics,
    sufficient_statistics_kn,
    update_log_weights,
    voxel_features,
)
from torchhand.layout import NUM_COMPONENTS, NUM_SEGMENTS
from torchhand.so3 import exp


def _setup(B=2, N=30, K=NUM_SEGMENTS, seed=0):
    g = torch.Generator().manual_seed(seed)
    pts = torch.randn(B, N, 3, generator=g, dtype=torch.float64) * 0.05
    means = torch.randn(B, K, 3, generator=g, dtype=torch.float64) * 0.05
    R = exp(torch.randn(B, K, 3, generator=g, dtype=torch.float64))
    lam = torch.rand(B, K, 3, generator=g, dtype=torch.float64) * 1e-4 + 1e-5
    covs = R @ torch.diag_embed(lam) @ R.transpose(-1, -2)
    mask = torch.rand(B, N, generator=g) > 0.3
    lw = torch.log_softmax(torch.randn(B, K + 1, generator=g, dtype=torch.float64), -1)
    return pts, mask, means, covs, lw


def test_log_gaussians_against_naive_loop():
    pts, mask, means, covs, _ = _setup()
    P, logdet = torch.linalg.inv(covs), torch.logdet(covs)
    fast = log_gaussians(pts, means, P, logdet)
    for b in range(2):
        for k in range(16):
            d = torch.distributions.MultivariateNormal(means[b, k], covs[b, k])
            assert torch.allclose(fast[b, :, k], d.log_prob(pts[b]), atol=1e-8)


def test_e_step_against_naive_loop():
    pts, mask, means, covs, lw = _setup()
    P, logdet = torch.linalg.inv(covs), torch.logdet(covs)
    olog = outlier_log_density(pts, mask)
    resp, ll = e_step(pts, mask, means, P, logdet, lw, olog)
    assert resp.shape == (2, 30, 17)
    for b in range(2):
        total = 0.0
        for n in range(30):
            if not mask[b, n]:
                assert resp[b, n].abs().max() == 0
                continue
            logs = []
            for k in range(16):
                d = torch.distributions.MultivariateNormal(means[b, k], covs[b, k])
                logs.append(lw[b, k] + d.log_prob(pts[b, n]))
            logs.append(lw[b, 16] + olog[b])
            logs = torch.stack(logs)
            norm = torch.logsumexp(logs, 0)
            total += norm
            assert torch.allclose(resp[b, n], torch.exp(logs - norm), atol=1e-10)
        assert torch.allclose(ll[b], total, atol=1e-8)


def test_e_step_without_outliers_sums_to_one():
    pts, mask, means, covs, lw = _setup()
    P, logdet = torch.linalg.inv(covs), torch.logdet(covs)
    resp, _ = e_step(pts, mask, means, P, logdet, torch.log_softmax(lw[:, :16], -1))
    assert torch.allclose(resp.sum(-1), mask.double(), atol=1e-12)


def test_sufficient_statistics_against_naive():
    pts, mask, means, covs, lw = _setup()
    g = torch.Generator().manual_seed(3)
    resp = torch.rand(2, 30, 17, generator=g, dtype=torch.float64) * mask[..., None]
    st = sufficient_statistics(pts, resp)
    for b in range(2):
        for k in range(16):
            w = resp[b, :, k]
            n = w.sum()
            m = (w[:, None] * pts[b]).sum(0) / n
            S = ((pts[b] - m) * w[:, None]).T @ (pts[b] - m)
            assert torch.allclose(st.counts[b, k], n) and torch.allclose(st.means[b, k], m)
            assert torch.allclose(st.scatter[b, k], S, atol=1e-12)


def test_weights_floor_and_normalise():
    counts = torch.tensor([[100.0, 0.0, 50.0, 0.0]], dtype=torch.float64)
    w = update_log_weights(counts, torch.tensor([0.05, 0.05, 0.05, 0.05], dtype=torch.float64)).exp()
    # shares (2/3, 0, 1/3, 0), raised to the floor (2/3, 0.05, 1/3, 0.05), renormalised by their sum 1.1: the
    # floor after renormalisation is 0.05 / 1.1
    expected = torch.tensor([[2 / 3, 0.05, 1 / 3, 0.05]], dtype=torch.float64) / 1.1
    assert torch.allclose(w, expected, rtol=1e-12, atol=0)
    assert torch.allclose(w.sum(), torch.tensor(1.0, dtype=torch.float64), rtol=1e-12)
    assert torch.allclose(w.min(), torch.tensor(0.05 / 1.1, dtype=torch.float64), rtol=1e-12)
    # counts above the floor keep their ratio
    assert torch.allclose(w[0, 0] / w[0, 2], torch.tensor(2.0, dtype=torch.float64), rtol=1e-12)


def test_outlier_cap_bounds_the_last_weight():
    g = torch.Generator().manual_seed(5)
    counts = torch.rand(64, NUM_COMPONENTS, generator=g, dtype=torch.float64) * 10
    counts[:, -1] *= torch.logspace(-2, 3, 64, dtype=torch.float64)  # from no clutter to mostly clutter
    floor = torch.full((NUM_COMPONENTS,), 0.01, dtype=torch.float64)
    for cap in (0.3, 0.1, 0.02):
        w = update_log_weights(counts, floor, cap).exp()
        assert (w[:, -1] <= cap * (1 + 1e-12)).all()
        assert torch.allclose(w.sum(-1), torch.ones(64, dtype=torch.float64), rtol=1e-12)
        # below the cap, the outlier weight is the same as without one
        free = update_log_weights(counts, floor).exp()
        below = free[:, -1] < 0.5 * cap
        assert below.any() and torch.allclose(w[below], free[below], rtol=1e-12)
        assert (free[:, -1] > cap).any()


def test_kernels_are_the_public_functions_in_the_kn_layout():
    pts, mask, means, covs, lw = _setup()
    P, logdet = torch.linalg.inv(covs), torch.logdet(covs)
    olog = outlier_log_density(pts, mask)
    feats = voxel_features(pts)
    assert feats.shape == (2, 30, 10)
    assert torch.equal(feats[..., 6:9], pts) and (feats[..., 9] == 1).all()
    assert torch.allclose(feats[..., :3], pts**2) and torch.allclose(feats[..., 3], pts[..., 0] * pts[..., 1])
    logp = log_gaussians_kn(feats, means, P, logdet)
    assert logp.shape == (2, NUM_SEGMENTS, 30)
    assert torch.equal(logp.transpose(1, 2), log_gaussians(pts, means, P, logdet))
    weighted = log_gaussians_kn(feats, means, P, logdet, lw[:, :NUM_SEGMENTS])
    assert torch.allclose(weighted, logp + lw[:, :NUM_SEGMENTS, None], atol=1e-10)
    resp_kn, resp_out, ll_kn = e_step_kn(feats, mask, means, P, logdet, lw, olog)
    resp, ll = e_step(pts, mask, means, P, logdet, lw, olog)
    assert resp_kn.shape == (2, NUM_SEGMENTS, 30) and resp_out.shape == (2, 30)
    assert torch.equal(resp[..., :NUM_SEGMENTS], resp_kn.transpose(1, 2)) and torch.equal(resp[..., -1], resp_out)
    assert torch.equal(ll, ll_kn)
    no_out = e_step_kn(feats, mask, means, P, logdet, torch.log_softmax(lw[:, :NUM_SEGMENTS], -1))
    assert no_out[1] is None
    st_kn = sufficient_statistics_kn(feats, resp_kn)
    st = sufficient_statistics(pts, resp)
    for a, b in ((st.counts, st_kn.counts), (st.means, st_kn.means), (st.scatter, st_kn.scatter)):
        assert torch.equal(a, b)


def test_outlier_density_is_bounding_box():
    pts = torch.tensor([[[0.0, 0, 0], [0.1, 0.2, 0.3], [5.0, 5, 5]]])
    mask = torch.tensor([[True, True, False]])
    assert math.isclose(outlier_log_density(pts, mask, margin=0.0).item(), -math.log(0.1 * 0.2 * 0.3), rel_tol=1e-5)


def test_e_step_is_differentiable_and_equals_the_inplace_path():
    """Issue 11: backward through the public E-step raised an in-place error; now it runs out of place when an
    input requires grad, with the values of the in-place path bit for bit."""
    pts, mask, means, covs, lw = _setup(N=12)
    P, logdet = torch.linalg.inv(covs), torch.logdet(covs)
    olog = outlier_log_density(pts, mask)
    resp0, ll0 = e_step(pts, mask, means, P, logdet, lw, olog)
    m = means.clone().requires_grad_()
    resp, ll = e_step(pts, mask, m, P, logdet, lw, olog)
    assert torch.equal(resp.detach(), resp0) and torch.equal(ll.detach(), ll0)
    (ll.sum() + resp[..., 3].sum()).backward()
    assert m.grad is not None and torch.isfinite(m.grad).all()

    def f(x, mu):
        r, lik = e_step(x, mask, mu, P, logdet, lw, olog)
        return lik, r[..., :NUM_SEGMENTS]

    args = (pts.clone().requires_grad_(), means.clone().requires_grad_())
    assert torch.autograd.gradcheck(f, args, fast_mode=True)
    assert torch.autograd.gradgradcheck(f, args, fast_mode=True)


def test_outlier_density_without_voxel_slots():
    """``N = 0`` (every voxel dropped): the box of an empty frame, as for a frame whose mask is all False."""
    empty = outlier_log_density(torch.zeros(2, 0, 3), torch.zeros(2, 0, dtype=torch.bool))
    masked = outlier_log_density(torch.ones(2, 1, 3), torch.zeros(2, 1, dtype=torch.bool))
    assert empty.shape == (2,) and torch.allclose(empty, masked)
