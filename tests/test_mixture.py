import math

import torch

from torchhand.estimate.mixture import (
    e_step,
    log_gaussians,
    outlier_log_density,
    sufficient_statistics,
    update_log_weights,
)
from torchhand.so3 import exp


def _setup(B=2, N=30, K=16, seed=0):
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
    counts = torch.tensor([[100.0, 0.0, 50.0, 0.0]])
    lw = update_log_weights(counts, torch.tensor([0.05, 0.05, 0.05, 0.05]))
    w = lw.exp()
    assert torch.allclose(w.sum(), torch.tensor(1.0)) and (w >= 0.04).all()


def test_outlier_density_is_bounding_box():
    pts = torch.tensor([[[0.0, 0, 0], [0.1, 0.2, 0.3], [5.0, 5, 5]]])
    mask = torch.tensor([[True, True, False]])
    assert math.isclose(outlier_log_density(pts, mask, margin=0.0).item(), -math.log(0.1 * 0.2 * 0.3), rel_tol=1e-5)
