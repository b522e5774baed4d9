import math

import torch

from torchhand import so3


def _rotvecs(n, seed=0):
    g = torch.Generator().manual_seed(seed)
    w = torch.randn(n, 3, generator=g, dtype=torch.float64)
    return w / w.norm(dim=-1, keepdim=True) * torch.rand(n, 1, generator=g, dtype=torch.float64) * math.pi


def test_exp_is_rotation():
    R = so3.exp(_rotvecs(100))
    eye = torch.eye(3, dtype=torch.float64)
    assert torch.allclose(R @ R.transpose(-1, -2), eye.expand_as(R), atol=1e-12)
    assert torch.allclose(torch.det(R), torch.ones(100, dtype=torch.float64), atol=1e-12)


def test_log_exp_round_trip_including_zero_and_pi():
    w = torch.cat([_rotvecs(200), torch.zeros(1, 3, dtype=torch.float64), torch.tensor([[math.pi, 0, 0.0]])])
    w2 = so3.log(so3.exp(w))
    # at exactly pi the sign of the axis is arbitrary; compare rotations
    assert torch.allclose(so3.exp(w2), so3.exp(w), atol=1e-10)
    assert torch.allclose(w2[:-1], w[:-1], atol=1e-10)


def test_exp_gradient_at_zero_is_finite():
    w = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    so3.exp(w).sum().backward()
    assert torch.isfinite(w.grad).all()


def test_kabsch_recovers_transform():
    g = torch.Generator().manual_seed(1)
    src = torch.randn(4, 6, 3, generator=g, dtype=torch.float64)
    R = so3.exp(_rotvecs(4, 2))
    t = torch.randn(4, 3, generator=g, dtype=torch.float64)
    dst = src @ R.transpose(-1, -2) + t[:, None]
    R2, t2 = so3.kabsch(src, dst)
    assert torch.allclose(R2, R, atol=1e-10) and torch.allclose(t2, t, atol=1e-10)
