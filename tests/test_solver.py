import dataclasses

import pytest
import torch

from torchhand.solver import (
    ECM_DAMPING,
    SOLVER_DAMPING,
    DampingPolicy,
    LMState,
    gauss_newton,
    lm_start,
    lm_step,
    lm_update,
)


def _rosenbrock(x):
    # r = (10 (y - x^2), 1 - x): minimum at (1, 1)
    r = torch.stack([10 * (x[:, 1] - x[:, 0] ** 2), 1 - x[:, 0]], -1)
    J = torch.zeros(x.shape[0], 2, 2, dtype=x.dtype)
    J[:, 0, 0] = -20 * x[:, 0]
    J[:, 0, 1] = 10
    J[:, 1, 0] = -1
    return r, J


def _ill_conditioned(eps=1e-3):
    """A linear least-squares problem ``A x = b`` whose ``A^T A`` has a condition number of about 1.6e7."""
    A = torch.tensor([[1.0, 1.0], [1.0, 1.0 + eps]], dtype=torch.float64)
    b = torch.tensor([1.0, 2.0], dtype=torch.float64)

    def fn(x):
        return x @ A.T - b, A.expand(x.shape[0], 2, 2)

    return fn, torch.linalg.solve(A, b)


def _policy_kwargs(policy):
    return dict(
        damping=policy.initial,
        damping_down=policy.down,
        damping_up=policy.up,
        damping_floor=policy.floor,
        max_damping=policy.cap,
    )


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


def test_batched_equals_singles():
    g = torch.Generator().manual_seed(0)
    x0 = torch.randn(6, 2, generator=g, dtype=torch.float64) * 1.5
    x, info = gauss_newton(_rosenbrock, x0, max_iters=100)
    for i in range(6):
        x1, i1 = gauss_newton(_rosenbrock, x0[i : i + 1], max_iters=100)
        assert torch.equal(x1[0], x[i])
        assert i1.iterations[0] == info.iterations[i] and i1.converged[0] == info.converged[i]
        assert i1.damping[0] == info.damping[i]


def test_compaction_keeps_every_result():
    """With ``compact_fraction`` the batch shrinks to the elements still iterating (``fn`` sees their rows); every
    element's point, cost, iterations and flags are the ones without it."""
    g = torch.Generator().manual_seed(0)
    x0 = torch.randn(12, 2, generator=g, dtype=torch.float64) * 1.5
    seen = []

    def fn_rows(x, rows):
        seen.append(rows.clone())
        assert x.shape[0] == rows.shape[0]
        return _rosenbrock(x)

    x, info = gauss_newton(_rosenbrock, x0, max_iters=100)
    xc, ic = gauss_newton(fn_rows, x0, max_iters=100, compact_fraction=0.9)
    assert torch.equal(seen[0], torch.arange(12)) and len(seen[-1]) < 12  # it compacted
    assert torch.equal(xc, x) and torch.equal(ic.cost, info.cost) and torch.equal(ic.iterations, info.iterations)
    assert torch.equal(ic.converged, info.converged) and torch.equal(ic.damping, info.damping)


def test_hard_element_does_not_stop_or_slow_the_others():
    """An element that never converges (its cost ``exp(-2x)`` falls by the same factor at every step) leaves the
    others' results, iteration counts and damping as they are alone."""

    def fn(x):  # element 0: the endless descent; elements 1, 2: Rosenbrock
        e = torch.exp(-x[:1])
        r_r, J_r = _rosenbrock(x[1:])
        return torch.cat([e, r_r]), torch.cat([torch.diag_embed(-e), J_r])

    x0 = torch.tensor([[0.0, 0.0], [-1.2, 1.0], [2.0, -1.0]], dtype=torch.float64)
    x, info = gauss_newton(fn, x0, max_iters=40)
    assert not info.converged[0] and info.iterations[0] == 40
    x_easy, info_easy = gauss_newton(_rosenbrock, x0[1:], max_iters=40)
    assert info_easy.converged.all() and (info_easy.iterations < 40).all()
    assert torch.equal(x[1:], x_easy)
    assert torch.equal(info.iterations[1:], info_easy.iterations)
    assert torch.equal(info.damping[1:], info_easy.damping)


def _random_state(B=5, D=3, M=4, seed=0):
    g = torch.Generator().manual_seed(seed)

    def rnd(*shape):
        return torch.randn(*shape, generator=g, dtype=torch.float64)

    return LMState(
        x=rnd(B, D),
        x_accepted=rnd(B, D),
        cost=rnd(B).abs(),
        damping=rnd(B).abs(),
        iterations=torch.arange(B),
        converged=torch.tensor([True, False] * (B // 2) + [False] * (B % 2)),
        residual=rnd(B, M),
        jacobian=rnd(B, M, D),
    )


def _assert_states_equal(a: LMState, b: LMState):
    for f in dataclasses.fields(LMState):
        va, vb = getattr(a, f.name), getattr(b, f.name)
        assert (va is None and vb is None) or torch.equal(va, vb), f.name


def test_select_round_trip():
    state = _random_state()
    keep = torch.tensor([4, 1, 2])
    part = state.select(keep)
    assert part.x.shape == (3, 3) and part.jacobian.shape == (3, 4, 3) and part.iterations.tolist() == [4, 1, 2]
    # indices and a bool mask select the same; selecting everything is the identity
    mask = torch.zeros(5, dtype=torch.bool)
    mask[[1, 2, 4]] = True
    _assert_states_equal(state.select(mask), state.select(torch.tensor([1, 2, 4])))
    _assert_states_equal(state.select(torch.arange(5)), state)
    # the inverse permutation gives the state back
    perm = torch.tensor([3, 0, 4, 1, 2])
    _assert_states_equal(state.select(perm).select(torch.argsort(perm)), state)
    # a state before its first evaluation has no cache, and selecting keeps it so
    empty = lm_start(state.x, SOLVER_DAMPING).select(keep)
    assert empty.residual is None and empty.jacobian is None and torch.isinf(empty.cost).all()


def test_update_and_step_commute_with_select():
    """Updating a compacted batch equals compacting the updated batch: the machine is per element."""
    state = _random_state(B=6, seed=1)
    g = torch.Generator().manual_seed(2)
    x = torch.randn(6, 3, generator=g, dtype=torch.float64)
    cost = torch.rand(6, generator=g, dtype=torch.float64) * 2
    r = torch.randn(6, 4, generator=g, dtype=torch.float64)
    J = torch.randn(6, 4, 3, generator=g, dtype=torch.float64)
    full, accept = lm_update(state, x, cost, r, J, ECM_DAMPING)
    keep = torch.tensor([5, 2, 3])
    part, accept_part = lm_update(state.select(keep), x[keep], cost[keep], r[keep], J[keep], ECM_DAMPING)
    _assert_states_equal(part, full.select(keep))
    assert torch.equal(accept_part, accept[keep])
    assert torch.allclose(lm_step(part), lm_step(full)[keep], rtol=1e-12, atol=0)


def test_update_accepts_only_active_finite_improvements():
    state = _random_state(B=4, seed=3)
    state.converged = torch.tensor([False, False, False, True])
    state.cost = torch.ones(4, dtype=torch.float64)
    cost = torch.tensor([0.5, 2.0, float("nan"), 0.1], dtype=torch.float64)
    x = torch.zeros(4, 3, dtype=torch.float64)
    r, J = torch.zeros(4, 4, dtype=torch.float64), torch.zeros(4, 4, 3, dtype=torch.float64)
    new, accept = lm_update(state, x, cost, r, J, SOLVER_DAMPING)
    assert accept.tolist() == [True, False, False, False]
    assert new.iterations.tolist() == (state.iterations + torch.tensor([1, 1, 1, 0])).tolist()
    assert torch.equal(new.x_accepted[0], x[0]) and torch.equal(new.x_accepted[1:], state.x_accepted[1:])
    assert new.cost.tolist() == [0.5, 1.0, 1.0, 1.0]
    # the damping: down on accept, up on reject, a converged element's left as it ended
    d = state.damping
    assert torch.equal(new.damping, torch.stack([d[0] / 3, d[1] * 4, d[2] * 4, d[3]]))


def test_damping_policy_rule_floor_and_cap():
    policy = DampingPolicy(initial=1e-3, down=3.0, up=4.0, floor=1e-7, cap=1e6)
    lam = torch.tensor([1e-3, 2e-7, 1e-3, 5e5], dtype=torch.float64)
    accept = torch.tensor([True, True, False, False])
    new = policy.update(lam, accept)
    assert torch.equal(new, torch.tensor([1e-3 / 3, 1e-7, 4e-3, 2e6], dtype=torch.float64))
    state = lm_start(torch.zeros(4, 2, dtype=torch.float64), policy)
    assert (state.damping == policy.initial).all()
    state.damping = new
    assert state.stalled(policy).tolist() == [False, False, False, True]
    state.converged = torch.tensor([False, False, False, True])
    assert not state.stalled(policy).any()  # a converged element is not active, so not stalled either
    # gauss_newton's defaults are the solver policy
    assert SOLVER_DAMPING.floor < ECM_DAMPING.floor and SOLVER_DAMPING.cap > ECM_DAMPING.cap


def test_stalled_element_ends_at_the_cap():
    """A Jacobian of the wrong sign makes every trial raise the cost: the element stalls, rejects until its
    damping passes the cap and ends where it started; the ECM loop's lower cap ends it after 15 rejections
    instead of 19."""

    def fn(x):
        return x.clone(), -torch.ones(x.shape[0], 1, 1, dtype=x.dtype)

    x0 = torch.full((1, 1), 0.5, dtype=torch.float64)
    for policy, rejections in ((SOLVER_DAMPING, 19), (ECM_DAMPING, 15)):
        x, info = gauss_newton(fn, x0, max_iters=100, **_policy_kwargs(policy))
        assert info.converged[0] and info.iterations[0] == rejections
        assert info.damping[0] > policy.cap >= info.damping[0] / policy.up
        assert torch.equal(x, x0) and info.cost[0] == 0.125


@pytest.mark.parametrize("eps", [1e-3, 1e-4])
def test_solver_floor_keeps_gauss_newton_fast_when_ill_conditioned(eps):
    """Why gauss_newton's damping may fall to 1e-9 and the ECM loop's only to 1e-7: on an ill-conditioned
    problem (cond(J^T J) about 1.6e7 and 1.6e9), whose Gauss-Newton model is exact, the lower floor reaches the
    solution in far fewer iterations."""
    fn, x_star = _ill_conditioned(eps)
    x0 = torch.zeros(1, 2, dtype=torch.float64)
    x_s, info_s = gauss_newton(fn, x0, max_iters=200, **_policy_kwargs(SOLVER_DAMPING))
    x_e, info_e = gauss_newton(fn, x0, max_iters=200, **_policy_kwargs(ECM_DAMPING))
    assert info_s.converged[0] and (x_s - x_star).norm() < 1e-6 * x_star.norm()
    assert 2 * info_s.iterations[0] < info_e.iterations[0]
    assert (x_e - x_star).norm() > (x_s - x_star).norm()
