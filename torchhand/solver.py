"""One batched Levenberg-Marquardt state machine with box limits and per-element convergence.

Three loops drive it: :func:`gauss_newton` (inverse kinematics, :meth:`HandModel.fit_keypoints`, and the
projections of both ECM M-steps) and the exact ECM loop (:mod:`torchhand.estimate.em`), which evaluates its
trials with an E-step and accepts them on the observed-data log-posterior. The shared parts live here:

- :class:`LMState`: the batched iteration state (trial and accepted point, cost, damping, iterations,
  converged flags, the residual and Jacobian cached at the accepted point), with :meth:`LMState.select` to
  compact the batch as elements converge;
- :func:`lm_start`, :func:`lm_update` (acceptance, caching, damping), :func:`lm_step` (the damped step from the
  cached linearisation) and :meth:`LMState.stalled`;
- :class:`DampingPolicy` and its two named instances, :data:`SOLVER_DAMPING` and :data:`ECM_DAMPING`.

Every batch element has its own damping, step acceptance and convergence: a hard element neither stops nor
slows the decisions of the others. Shapes: B batch elements, D parameters, M residuals.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass

import torch

__all__ = [
    "SolverInfo",
    "gauss_newton",
    "damped_step",
    "damped_step_normal",
    "DampingPolicy",
    "SOLVER_DAMPING",
    "ECM_DAMPING",
    "LMState",
    "lm_start",
    "lm_update",
    "lm_step",
]

ResidualFn = Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor]]
RetractFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


@dataclass(frozen=True)
class DampingPolicy:
    """How the Marquardt damping of each element moves.

    Attributes:
        initial: the damping of the first step.
        down, up: divide by ``down`` after an accepted trial (never below ``floor``); multiply by ``up`` after a
            rejected one.
        floor: the smallest damping an accepted trial leads to.
        cap: an element whose damping passes this has stalled: no step, however short, is accepted, so it sits
            at a minimum (to the precision its cost is computed with) and ends.
    """

    initial: float = 1e-3
    down: float = 3.0
    up: float = 4.0
    floor: float = 1e-9
    cap: float = 1e8

    def update(self, damping: torch.Tensor, accept: torch.Tensor) -> torch.Tensor:
        """The next damping ``(B,)`` from the current one and the acceptance flags ``(B,)``."""
        return torch.where(accept, (damping / self.down).clamp(min=self.floor), damping * self.up)


# Two policies, one rule (divide by 3 on accept, multiply by 4 on reject, start at 1e-3); they differ in range.
#: :func:`gauss_newton` solves least-squares problems to convergence, and its Gauss-Newton model is the exact
#: local model of the cost it accepts on. Its damping may fall to 1e-9, which restores the speed of the pure
#: Gauss-Newton step on ill-conditioned problems: with the ECM loop's floor of 1e-7 a least-squares problem whose
#: ``J^T J`` has a condition number near 1e7 takes more than twice the iterations (``tests/test_solver.py``
#: shows it). It gives up only past 1e8, where even a gradient step of relative length 1e-8 fails to lower the
#: cost.
SOLVER_DAMPING = DampingPolicy(floor=1e-9, cap=1e8)

#: The exact ECM loop's own range. Its steps come from the EM surrogate, which each E-step moves, not from the
#: objective it accepts on (the observed-data log-posterior), so EM converges linearly whatever the damping and
#: the range matters little there: tracking the demo's sequences with :data:`SOLVER_DAMPING` gives the same
#: keypoint errors (within 0.002 mm) with a few tenths of an iteration more or fewer per frame, and
#: ``tests/test_ecm.py`` checks that both give the same fit. The loop keeps the values it was tuned with,
#: because its trajectories, and so the demo's numbers, change with them at the level of float noise.
ECM_DAMPING = DampingPolicy(floor=1e-7, cap=1e6)


@dataclass
class SolverInfo:
    """Per-element outcome of :func:`gauss_newton`; all fields are ``(B,)`` tensors."""

    iterations: torch.Tensor
    cost: torch.Tensor
    converged: torch.Tensor
    damping: torch.Tensor


@dataclass
class LMState:
    """The iteration state of a batch of least-squares problems, every field a batched tensor.

    Attributes:
        x: ``(B, D)`` the point evaluated last (the latest trial).
        x_accepted: ``(B, D)`` the best point so far, where the cache below was evaluated.
        cost: ``(B,)`` the cost at ``x_accepted`` (minimised; ``+inf`` before the first evaluation).
        damping: ``(B,)`` the Marquardt damping of the next step.
        iterations: ``(B,)`` long, evaluations while the element was active.
        converged: ``(B,)`` bool, the element has ended (it is left alone from then on).
        residual: ``(B, M)`` residuals at ``x_accepted`` (None before the first evaluation).
        jacobian: ``(B, M, D)`` their Jacobian with respect to the local increment (None likewise).
    """

    x: torch.Tensor
    x_accepted: torch.Tensor
    cost: torch.Tensor
    damping: torch.Tensor
    iterations: torch.Tensor
    converged: torch.Tensor
    residual: torch.Tensor | None = None
    jacobian: torch.Tensor | None = None

    @property
    def active(self) -> torch.Tensor:
        """``(B,)`` bool: the elements still iterating."""
        return ~self.converged

    def stalled(self, policy: DampingPolicy) -> torch.Tensor:
        """``(B,)`` bool: active elements whose damping has passed the policy's cap."""
        return self.active & (self.damping > policy.cap)

    def select(self, keep: torch.Tensor) -> LMState:
        """The state of the elements ``keep`` (indices ``(B',)`` or a bool mask ``(B,)``), e.g. to compact a batch."""
        return LMState(**{f.name: _index(getattr(self, f.name), keep) for f in dataclasses.fields(self)})

    def info(self) -> SolverInfo:
        """The per-element outcome."""
        return SolverInfo(iterations=self.iterations, cost=self.cost, converged=self.converged, damping=self.damping)


def _index(t: torch.Tensor | None, keep: torch.Tensor) -> torch.Tensor | None:
    return None if t is None else t[keep]


def lm_start(
    x: torch.Tensor,
    policy: DampingPolicy,
    cost: torch.Tensor | None = None,
    residual: torch.Tensor | None = None,
    jacobian: torch.Tensor | None = None,
    converged: torch.Tensor | None = None,
) -> LMState:
    """The state before the first step from ``x (B, D)``.

    With ``cost``, ``residual``, ``jacobian`` (the evaluation at ``x``) the start counts as accepted; without
    them the first :func:`lm_update` evaluates ``x`` and accepts it (its cost starts at ``+inf``).
    """
    B = x.shape[0]
    if cost is None:
        cost = torch.full((B,), float("inf"), dtype=x.dtype, device=x.device)
    if converged is None:
        converged = torch.zeros(B, dtype=torch.bool, device=x.device)
    return LMState(
        x=x,
        x_accepted=x,
        cost=cost,
        damping=torch.full((B,), policy.initial, dtype=x.dtype, device=x.device),
        iterations=torch.zeros(B, dtype=torch.long, device=x.device),
        converged=converged,
        residual=residual,
        jacobian=jacobian,
    )


def lm_update(
    state: LMState,
    x: torch.Tensor,
    cost: torch.Tensor,
    residual: torch.Tensor,
    jacobian: torch.Tensor,
    policy: DampingPolicy,
) -> tuple[LMState, torch.Tensor]:
    """Take the evaluation of a trial ``x (B, D)``: ``cost (B,)``, ``residual (B, M)``, ``jacobian (B, M, D)``.

    An active element accepts the trial when its cost is finite and not above the accepted one; the accepted
    point, cost and cached linearisation move to the trial there. Every active element counts an iteration and
    its damping follows ``policy`` (a converged element's is left as it ended). Convergence is the caller's
    decision. Returns the new state and the
    acceptance flags ``(B,)``.
    """
    active = state.active
    accept = active & (cost <= state.cost) & torch.isfinite(cost)
    r_acc = residual if state.residual is None else state.residual
    J_acc = jacobian if state.jacobian is None else state.jacobian
    new = LMState(
        x=x,
        x_accepted=torch.where(accept[:, None], x, state.x_accepted),
        cost=torch.where(accept, cost, state.cost),
        damping=torch.where(active, policy.update(state.damping, accept), state.damping),
        iterations=state.iterations + active.long(),
        converged=state.converged,
        residual=torch.where(accept[:, None], residual, r_acc),
        jacobian=torch.where(accept[:, None, None], jacobian, J_acc),
    )
    return new, accept


def lm_step(state: LMState, lower: torch.Tensor | None = None, upper: torch.Tensor | None = None) -> torch.Tensor:
    """The damped step ``dx (B, D)`` from the accepted point's cached linearisation (see :func:`damped_step`)."""
    return damped_step(state.residual, state.jacobian, state.damping, state.x_accepted, lower, upper)


def damped_step(
    r: torch.Tensor,
    J: torch.Tensor,
    damping: torch.Tensor,
    x: torch.Tensor | None = None,
    lower: torch.Tensor | None = None,
    upper: torch.Tensor | None = None,
) -> torch.Tensor:
    """One Levenberg-Marquardt step ``dx (B, D)`` for residuals ``r (B, M)`` with Jacobian ``J (B, M, D)``.

    Solves ``(J^T J + damping (diag(J^T J) + eps)) dx = -J^T r`` by Cholesky. Parameters that sit on a limit
    with the gradient pushing them outwards are held fixed for the step (a projected Newton active set).
    """
    g = (J.transpose(-1, -2) @ r[..., None]).squeeze(-1)
    H = J.transpose(-1, -2) @ J
    return damped_step_normal(H, g, damping, x, lower, upper)


def damped_step_normal(
    H: torch.Tensor,
    g: torch.Tensor,
    damping: torch.Tensor,
    x: torch.Tensor | None = None,
    lower: torch.Tensor | None = None,
    upper: torch.Tensor | None = None,
) -> torch.Tensor:
    """:func:`damped_step` from the normal equations ``H (B, D, D)``, gradient ``g (B, D)``."""
    D = g.shape[-1]
    diag = torch.diagonal(H, dim1=-2, dim2=-1)
    eps = 1e-9 * diag.mean(-1, keepdim=True).clamp(min=1e-30) + 1e-30
    Hd = H + torch.diag_embed(damping[:, None] * (diag + eps) + eps)
    if x is not None and lower is not None and upper is not None:
        tol = 1e-9 * (1 + x.abs())
        fixed = ((x <= lower + tol) & (g > 0)) | ((x >= upper - tol) & (g < 0))
        free = (~fixed).to(H.dtype)
        Hd = Hd * free[:, :, None] * free[:, None, :] + torch.diag_embed(1 - free)
        g = g * free
    L, info = torch.linalg.cholesky_ex(Hd)
    bad = info > 0
    if bool(bad.any()):  # not positive definite in floating point: fall back to a gradient step
        eye = torch.eye(D, dtype=H.dtype, device=H.device)
        L = torch.where(bad[:, None, None], eye * (diag.abs().max(-1).values[:, None, None] + 1).sqrt(), L)
    return -torch.cholesky_solve(g[..., None], L).squeeze(-1)


def _add(x: torch.Tensor, dx: torch.Tensor) -> torch.Tensor:
    return x + dx


def _half_squared_norm(r: torch.Tensor) -> torch.Tensor:
    return 0.5 * (r * r).sum(-1)


def gauss_newton(
    fn: ResidualFn,
    x0: torch.Tensor,
    retract: RetractFn | None = None,
    lower: torch.Tensor | None = None,
    upper: torch.Tensor | None = None,
    max_iters: int = 50,
    damping: float = SOLVER_DAMPING.initial,
    rtol: float = 1e-7,
    atol: float = 0.0,
    step_tol: float = 1e-9,
    max_damping: float = SOLVER_DAMPING.cap,
    cost_tol: float = 0.0,
    damping_down: float = SOLVER_DAMPING.down,
    damping_up: float = SOLVER_DAMPING.up,
    damping_floor: float = SOLVER_DAMPING.floor,
    compact_fraction: float = 0.0,
) -> tuple[torch.Tensor, SolverInfo]:
    """Minimise ``0.5 |r(x)|^2`` per batch element from ``x0 (B, D)``.

    Args:
        fn: ``x (B, D) -> (r (B, M), J (B, M, D))``, residuals and their Jacobian with respect to the local
            increment that ``retract`` applies.
        retract: ``(x, dx) -> x'`` applies an increment (default ``x + dx``); use it for manifold parameters.
        lower, upper: ``(D,)`` limits (``+-inf`` where unbounded); every iterate is clamped into them.
        max_iters: iteration cap. damping: initial Marquardt damping.
        rtol, atol: an accepted step that lowers the cost by less than ``rtol * cost + atol`` ends the element.
        step_tol: an element also ends when its step norm falls below this.
        max_damping: an element whose damping passes this without progress is at a minimum and ends.
        cost_tol: an element whose cost falls to this is done (the residual is as small as it needs to be).
        damping_down, damping_up: factors applied to the damping after an accepted / a rejected step;
            damping_floor: the smallest damping (the defaults are :data:`SOLVER_DAMPING`).
        compact_fraction: once fewer than this fraction of the working batch is still iterating, the batch is
            compacted to those elements, so a few slow ones do not keep the whole batch iterating (0: never).
            With it ``fn`` is called as ``fn(x, rows)``: ``rows (B',)`` are the batch indices of the elements
            that ``x (B', D)`` holds. Every element's iterations are the same as without it.

    Returns:
        ``x (B, D)`` and a :class:`SolverInfo`. A step is only accepted when it does not raise the cost, so the
        returned cost never exceeds the starting one.
    """
    retract = retract or _add
    policy = DampingPolicy(initial=damping, down=damping_down, up=damping_up, floor=damping_floor, cap=max_damping)

    def clamp(x):
        if lower is None:
            return x
        return torch.maximum(torch.minimum(x, upper), lower)

    compact = compact_fraction > 0
    rows = torch.arange(x0.shape[0], device=x0.device)  # the batch indices of the working set

    def evaluate(x):
        return fn(x, rows) if compact else fn(x)

    x = clamp(x0)
    r, J = evaluate(x)
    cost = _half_squared_norm(r)
    state = lm_start(x, policy, cost, r, J, converged=cost <= cost_tol)
    out = state.select(rows) if compact else state  # the whole batch's outcome (a copy, written back to)
    for _ in range(max_iters):
        dx = lm_step(state, lower, upper)
        x_new = clamp(retract(state.x_accepted, dx))
        r_new, J_new = evaluate(x_new)
        cost_new = _half_squared_norm(r_new)
        active, cost_old = state.active, state.cost
        state, accept = lm_update(state, x_new, cost_new, r_new, J_new, policy)
        small = (cost_old - cost_new) <= rtol * cost_old + atol
        tiny_step = dx.norm(dim=-1) < step_tol
        done = state.converged | (accept & (small | tiny_step)) | state.stalled(policy) | (active & tiny_step)
        state.converged = done | (state.cost <= cost_tol)
        if bool(state.converged.all()):
            break
        if compact and int(state.active.sum()) < compact_fraction * len(rows):
            _write_back(out, rows, state)
            keep = state.active.nonzero().squeeze(1)
            rows, state = rows[keep], state.select(keep)
    if compact:
        _write_back(out, rows, state)
        state = out
    return state.x_accepted, state.info()


def _write_back(out: LMState, rows: torch.Tensor, state: LMState) -> None:
    """Copy the outcome of the working set ``state`` into ``out`` at the batch indices ``rows``."""
    for name in ("x_accepted", "cost", "damping", "iterations", "converged"):
        getattr(out, name)[rows] = getattr(state, name)
