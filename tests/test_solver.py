import torch

from torchhand.solver import gauss_newton


def _rosenbrock(x):
    # r = (10 (y - x^2), 1 - x): minimum at (1, 1)
    r = torch.stack([10 * (x[:, 1] - x[:, 0] ** 2), 1 - x[:, 0]], -1)
    J = torch.zeros(x.shape[0], 2, 2, dtype=x.dtype)
    J[:, 0, 0] = -20 * x[:, 0]
    J[:, 0, 1] = 10
    J[:, 1, 0] = -1
    return r, J


def test_converges_per_element_and_cost_never_rises():
    x0 = torch.tensor([[-1.2, 1.0], [1.0, 1.0], [0.5, -0.3]], dtype=torch.float64)
    costs = []

    def fn(x):
        r, J = _rosenbrock(x)
        costs.append(0.5 * (r * r).sum(-1))
        return r, J

    x, info = gauss_newton(fn, x0, max_iters=200)
    assert torch.allclose(x, torch.ones_like(x), atol=1e-6)
    assert info.converged.all()
    # the element starting at the minimum stops at once; the others take longer
    assert info.iterations[1] < info.iterations[0]
    assert (info.cost <= 0.5 * (_rosenbrock(x0)[0] ** 2).sum(-1) + 1e-15).all()


def test_accepted_steps_never_increase_cost():
    x0 = torch.tensor([[-1.2, 1.0], [2.0, -1.0]], dtype=torch.float64)
    prev = None
    for iters in range(1, 30):
        _, info = gauss_newton(_rosenbrock, x0, max_iters=iters)
        if prev is not None:
            assert (info.cost <= prev + 1e-15).all()
        prev = info.cost


def test_limits_are_respected():
    # minimum at (1, 1) lies outside x <= 0.5: the solution must sit on the bound
    lower = torch.tensor([-10.0, -10.0], dtype=torch.float64)
    upper = torch.tensor([0.5, 10.0], dtype=torch.float64)
    x, info = gauss_newton(_rosenbrock, torch.tensor([[-1.0, 0.0]], dtype=torch.float64), None, lower, upper, 200)
    assert x[0, 0] <= 0.5 + 1e-12
    assert abs(x[0, 0].item() - 0.5) < 1e-6 and abs(x[0, 1].item() - 0.25) < 1e-6
