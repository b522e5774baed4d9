"""The gradient contract: implicit gradients against central finite differences of the converged solution."""

import pytest
import torch

from torchhand.hand.model import HandModel
from torchhand.layout import JOINTS
from torchhand.nn.implicit import hessian, negative_log_posterior, newton_polish
from torchhand.nn.refiner import HandRefiner, refiner_config

from .conftest import fill_frames, random_poses


def _frames(model, n=1, seed=0):
    g = torch.Generator().manual_seed(seed)
    truth = random_poses(model, n, seed=seed, rot=0.5, trans=0.02)
    truth[:, JOINTS] = model.random_pose(n, generator=g, margin=0.15)[:, JOINTS]  # away from the limits
    points, mask, _ = fill_frames(model, truth, 0.007)
    points = points + 5e-4 * torch.randn(points.shape, generator=g, dtype=torch.float64)  # no bounding-box ties
    init = truth.clone()
    init[:, JOINTS] += 0.03 * torch.randn(n, 21, generator=g, dtype=torch.float64)
    return truth, points, mask, init


def _solution(model, points, mask, init, start, constants):
    """The converged solution of the refined objective (constants held), by Newton to machine precision."""

    def fn(x):
        return negative_log_posterior(model, x, points, mask, init, constants)

    x, ok, _ = newton_polish(fn, start, model.lower, model.upper, iters=10, tol=1e-14)
    return x


@pytest.fixture(scope="module")
def fitted(model64):
    truth, points, mask, init = _frames(model64, 2)
    refiner = HandRefiner(model64, backward="implicit", config=refiner_config(coarse_to_fine=()))
    p = points.clone().requires_grad_()
    x0 = init.clone().requires_grad_()
    result = refiner(p, mask, init_pose=x0)
    return refiner, points, mask, init, p, x0, result


def test_polished_solution_is_stationary(fitted, model64):
    refiner, points, mask, init, _, _, result = fitted
    assert result.pose.requires_grad and result.converged.all()

    def fn(x):
        return negative_log_posterior(model64, x, points, mask, init, result.constants)

    _, g, H = hessian(fn, result.pose.detach())
    assert g.abs().max() < 1e-6 * H.diagonal(dim1=-2, dim2=-1).abs().max()
    assert torch.linalg.eigvalsh(H).min() > 0  # a minimum


@pytest.mark.parametrize("wrt", ["points", "init"])
def test_implicit_gradient_matches_central_differences(fitted, model64, wrt):
    refiner, points, mask, init, p, x0, result = fitted
    g = torch.Generator().manual_seed(7)
    c = torch.randn(result.pose.shape, generator=g, dtype=torch.float64)  # L = <c, x*>
    grad_p, grad_x0 = torch.autograd.grad((c * result.pose).sum(), (p, x0), retain_graph=True)
    start = result.pose.detach()
    eps = 1e-5
    if wrt == "points":
        d = torch.randn(points.shape, generator=g, dtype=torch.float64) * mask[..., None]
        analytic = (grad_p * d).sum()
        plus = _solution(model64, points + eps * d, mask, init, start, result.constants)
        minus = _solution(model64, points - eps * d, mask, init, start, result.constants)
    else:
        d = torch.zeros_like(init)
        d[:, JOINTS] = torch.randn(init.shape[0], 21, generator=g, dtype=torch.float64)
        analytic = (grad_x0 * d).sum()
        assert grad_x0[:, :6].abs().max() == 0  # the palm is not tied to its start
        plus = _solution(model64, points, mask, init + eps * d, start, result.constants)
        minus = _solution(model64, points, mask, init - eps * d, start, result.constants)
    numeric = (c * (plus - minus)).sum() / (2 * eps)
    assert abs(analytic - numeric) <= 1e-4 * abs(numeric), (analytic.item(), numeric.item())


@pytest.mark.slow
def test_gauss_newton_hessian_is_an_approximation(model64):
    truth, points, mask, init = _frames(model64, 1, seed=2)
    cfg = refiner_config(coarse_to_fine=())
    x0 = init.clone().requires_grad_()
    exact = HandRefiner(model64, backward="implicit", config=cfg)(points, mask, init_pose=x0)
    (ge,) = torch.autograd.grad(exact.pose[:, JOINTS].sum(), x0)
    x0b = init.clone().requires_grad_()
    gn = HandRefiner(model64, backward="implicit", config=cfg, hessian="gauss-newton")(points, mask, init_pose=x0b)
    (gg,) = torch.autograd.grad(gn.pose[:, JOINTS].sum(), x0b)
    torch.testing.assert_close(gn.pose, exact.pose)  # the same solution; only its derivative differs
    rel = (gg - ge).norm() / ge.norm()
    assert 0 < rel < 1.0  # approximate, same direction of magnitude (the benchmark reports the number)


@pytest.mark.slow
def test_learnable_shape_gets_an_implicit_gradient(model64):
    try:
        model = HandModel(dtype=torch.float64, learnable_shape=True)
    except TypeError:
        pytest.skip("HandModel(learnable_shape=True) not available yet")
    truth, points, mask, init = _frames(model, 1, seed=3)
    refiner = HandRefiner(model, backward="implicit", config=refiner_config(coarse_to_fine=()))
    result = refiner(points, mask, init_pose=init)
    (g,) = torch.autograd.grad(result.keypoints.sum(), model.shape_vector)
    assert torch.isfinite(g).all() and g.abs().sum() > 0
    g_ = torch.Generator().manual_seed(1)
    d = torch.randn(model.shape_vector.shape, generator=g_, dtype=torch.float64) * 1e-2
    eps = 1e-5
    start = result.pose.detach()
    base = model.shape_vector.detach().clone()
    sols = []
    for s in (1, -1):
        with torch.no_grad():
            model.shape_vector.copy_(base + s * eps * d)
        x = _solution(model, points, mask, init, start, result.constants)
        with torch.no_grad():
            sols.append(model.keypoints(x).sum())
    with torch.no_grad():
        model.shape_vector.copy_(base)
    numeric = (sols[0] - sols[1]) / (2 * eps)
    analytic = (g * d).sum()
    assert abs(analytic - numeric) <= 1e-4 * abs(numeric), (analytic.item(), numeric.item())
