"""The constrained M-steps of ECM, both as batched Gauss-Newton problems over the 27 pose parameters.

``paper``: the paper's M-step (Cheng & Trivedi, section 4). Weighted means and covariances per component,
eigen-decomposition and eigenvalue clamping to the segment's fixed shape (eqs. 2-3), extraction of each
segment's rotation among the 24 proper rotations built from eigenvector order and sign (section 4.2), then the
projection onto feasible poses: Gauss-Newton bringing the model's segment means and rotations to the extracted
ones. Joint constraints (eqs. 4-6) hold by construction, since the pose is in joint coordinates.

``exact``: maximises the expected complete-data log-likelihood directly, with ``Sigma_k = R_k Lambda_k R_k^T``:
``sum_k N_k (m_k - mu_k)^T P_k (m_k - mu_k) + tr(P_k S_k)`` written as a sum of squares and minimised by
Gauss-Newton. No eigenvectors, so no ambiguity.

Both add a weak prior pulling the joint angles towards the frame's starting pose, so a segment without voxels
keeps its place.
"""

from __future__ import annotations

import itertools

import torch

from torchhand.estimate.mixture import Statistics
from torchhand.hand.model import HandModel
from torchhand.hand.state import retract_pose
from torchhand.layout import JOINTS, NUM_JOINTS, NUM_PARAMS
from torchhand.so3 import skew
from torchhand.solver import SolverInfo, gauss_newton

__all__ = [
    "ExactObjective",
    "segment_shape",
    "clamp_eigenvalues",
    "rotation_candidates",
    "allowed_permutations",
    "extract_rotations",
    "exact_m_step",
    "paper_m_step",
]

# 6 permutations x 8 sign patterns; the proper ones (det +1) are the 24 rotations of section 4.2
_PERMS = torch.tensor(list(itertools.permutations(range(3))))
_SIGNS = torch.tensor(list(itertools.product([1.0, -1.0], repeat=3)))
# the 48 patterns applied to the identity: which of them are proper
_PATTERN_DET = (torch.eye(3)[:, _PERMS].movedim(-2, -3)[:, None] * _SIGNS[:, None, :]).reshape(48, 3, 3)
_PROPER = torch.linalg.det(_PATTERN_DET) > 0
#: (24, 3): the eigenvector order each proper candidate uses (column a of a candidate is +-A[:, perm[a]])
CANDIDATE_PERMUTATIONS = _PERMS[:, None, :].expand(6, 8, 3).reshape(48, 3)[_PROPER]


def segment_shape(model: HandModel) -> tuple[torch.Tensor, torch.Tensor]:
    """The fixed shape of each segment: variances ``(16, 3)`` ascending and local principal axes
    ``U (16, 3, 3)`` (columns, a proper rotation), with ``Sigma_local = U diag(lambda) U^T``: the model's
    buffers ``segment_variances`` and ``segment_axes_local``."""
    return model.segment_variances, model.segment_axes_local


def clamp_eigenvalues(cov: torch.Tensor, shape_eigenvalues: torch.Tensor):
    """Eqs. 2-3: ``cov = A diag(lambda) A^T`` -> ``Xi = A diag(zeta) A^T``.

    ``cov (..., 3, 3)``; ``shape_eigenvalues (..., 3)`` ascending (the segment's measured sizes). The data
    eigenvalues are sorted ascending too, so each is replaced by the measured value of the same rank.
    Returns ``Xi (..., 3, 3)``, the eigenvectors ``A (..., 3, 3)`` (columns, ascending) and the data
    eigenvalues.
    """
    evals, A = torch.linalg.eigh(cov.double())
    A = A.to(cov.dtype)
    Xi = A @ torch.diag_embed(shape_eigenvalues.to(cov.dtype)) @ A.transpose(-1, -2)
    return Xi, A, evals.to(cov.dtype)


def rotation_candidates(A: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The 24 proper rotations from eigenvectors ``A (..., 3, 3)`` (columns) by reordering and sign.

    Returns ``C (..., 24, 3, 3)`` with ``det C = +1`` and the permutation ``(24, 3)`` each one uses
    (column ``a`` of a candidate is ``+-A[:, perm[a]]``).
    """
    P = _PERMS.to(A.device)
    S = _SIGNS.to(A.device, A.dtype)
    # make every A proper first (flip its last column where det < 0), so that the same 24 of the 48
    # order/sign patterns are proper for every batch element
    flip = torch.where(torch.linalg.det(A) < 0, -1.0, 1.0).to(A.dtype)
    A = torch.cat([A[..., :2], A[..., 2:] * flip[..., None, None]], -1)
    cols = A[..., :, P]  # (..., 3, 6, 3): permuted columns
    cols = cols.movedim(-2, -3)  # (..., 6, 3, 3)
    cand = cols[..., :, None, :, :] * S[:, None, :]  # (..., 6, 8, 3, 3)
    cand = cand.reshape(*A.shape[:-2], 48, 3, 3)
    return cand[..., _PROPER.to(A.device), :, :], CANDIDATE_PERMUTATIONS.to(A.device)


def allowed_permutations(shape_eigenvalues: torch.Tensor, perm: torch.Tensor, tie_ratio: float) -> torch.Tensor:
    """``(16, 24)`` bool: permutations that only reorder axes the model cannot tell apart by size.

    A finger's two radial axes are equal (its long axis is fixed: the model's ``y``); the palm's shortest axis
    is fixed (its ``z``); model variances within ``tie_ratio`` of each other count as tied.
    """
    lam = shape_eigenvalues  # (16, 3) ascending
    lam_p = lam[:, perm]  # (16, 24, 3): model variance of the axis each slot is taken from
    ratio = torch.maximum(lam_p, lam[:, None, :]) / torch.minimum(lam_p, lam[:, None, :])
    return (ratio <= tie_ratio).all(-1)


def extract_rotations(A: torch.Tensor, U: torch.Tensor, R_current: torch.Tensor, allowed: torch.Tensor) -> torch.Tensor:
    """Section 4.2: pick each segment's world rotation among the 24 candidates.

    Args:
        A: ``(B, K, 3, 3)`` data eigenvectors (columns ascending by eigenvalue).
        U: ``(K, 3, 3)`` the segment's local principal axes (ascending model variances).
        R_current: ``(B, K, 3, 3)`` the current estimate's segment rotations.
        allowed: ``(K, 24)`` candidates that respect the model's axis order.

    Returns ``(B, K, 3, 3)``: among the allowed candidates ``C U^T`` the one closest (chordal distance) to
    the current estimate, which the current, kinematically feasible pose makes the one that best satisfies
    the joint constraints with its neighbours.
    """
    C, _ = rotation_candidates(A)  # (B, K, 24, 3, 3)
    R_cand = C @ U[:, None].transpose(-1, -2)
    dist = ((R_cand - R_current[:, :, None]) ** 2).sum((-1, -2))
    dist = torch.where(allowed, dist, torch.full_like(dist, float("inf")))
    best = dist.argmin(-1)
    return torch.gather(R_cand, 2, best[..., None, None, None].expand(*best.shape, 1, 3, 3)).squeeze(2)


def prior_weights(model: HandModel, counts: torch.Tensor, prior_weight: float, support_weight: float):
    """Per-joint prior weights ``(B, 21)``: ``prior_weight`` plus, for a joint whose segment has fewer than half
    the voxels its volume share predicts, ``support_weight`` times the shortfall. A segment without voxels thus
    keeps the joint angles it started the frame with."""
    share = model.segment_volumes / model.segment_volumes.sum()
    expected = share * counts.sum(-1, keepdim=True)  # (B, 16)
    # only a real shortage counts: below half the expected voxels (partial views and bulges are normal)
    missing = (0.5 * expected - counts).clamp(min=0)[:, model.joint_segment]  # (B, 21)
    return prior_weight + support_weight * missing


def _prior(pose, prior_pose, prior_weight):
    """Residuals ``sqrt(w) (theta - theta_0)`` of a quadratic joint prior; ``prior_weight`` a number or (B, 21)."""
    w = torch.as_tensor(prior_weight, dtype=pose.dtype, device=pose.device).sqrt()
    w = w.expand(pose.shape[0], NUM_JOINTS) if w.dim() < 2 else w
    r = w * (pose[:, JOINTS] - prior_pose[:, JOINTS])
    J = pose.new_zeros(pose.shape[0], NUM_JOINTS, NUM_PARAMS)
    J[:, :, JOINTS] = torch.diag_embed(w)
    return r, J


class ExactObjective:
    """The exact M-step's objective as least squares: ``(x, state) -> (r (B, M), J (B, M, 27))``.

    ``0.5 |r|^2 = 0.5 sum_k [N_k (m_k - mu_k)^T P_k (m_k - mu_k) + tr(P_k S_k)] + prior`` with
    ``P_k = R_k U_k diag(1/lambda_k) U_k^T R_k^T``: the mean term as ``sqrt(N_k) lambda^-1/2 Q_k^T (m_k - mu_k)``
    and the scatter term as ``L_k^T q_a / sqrt(lambda_a)`` for ``S_k = L_k L_k^T`` and the world principal axes
    ``q_a`` (columns of ``Q_k = R_k U_k``).
    """

    def __init__(self, model, stats, prior_pose, prior_weight=1.0, extra_variance=0.0):
        lam, U = segment_shape(model)
        self.U = U
        self.isl = (lam + extra_variance).rsqrt()  # (K, 3)
        self.stats = stats
        self.prior_pose, self.prior_weight = prior_pose, prior_weight
        self.sqrtN = stats.counts.clamp(min=0).sqrt()
        eye = torch.eye(3, dtype=stats.scatter.dtype, device=stats.scatter.device)
        self.Lt = torch.linalg.cholesky_ex(stats.scatter + 1e-12 * eye)[0].transpose(-1, -2)

    def __call__(self, x, st):
        B = x.shape[0]
        isl, Lt = self.isl, self.Lt
        Q = st.T_world_segment[..., :3, :3] @ self.U  # (B, K, 3, 3): world principal axes as columns
        Qt = Q.transpose(-1, -2)  # rows q_a
        v = self.stats.means - st.means  # (B, K, 3)
        scale = self.sqrtN[..., None] * isl  # (B, K, 3)
        r_mean = scale * (Qt @ v[..., None]).squeeze(-1)
        qxv = torch.linalg.cross(Qt, v[:, :, None, :].expand_as(Qt), dim=-1)  # (B, K, 3, 3)
        J_mean = scale[..., None] * (qxv @ st.J_rotations - Qt @ st.J_means)  # (B, K, 3, 27)
        r_sc = (Lt @ Q) * isl[:, None, :]  # (B, K, 3 i, 3 a)
        # d(L^T q_a) = -L^T [q_a]_x dw
        J_sc = -(Lt[:, :, None] @ skew(Qt) @ st.J_rotations[:, :, None]) * isl[None, :, :, None, None]
        J_sc = J_sc.transpose(2, 3)  # (B, K, 3 i, 3 a, 27) to match r_sc's (i, a) order
        rp, Jp = _prior(x, self.prior_pose, self.prior_weight)
        r = torch.cat([r_mean.reshape(B, -1), r_sc.reshape(B, -1), rp], -1)
        J = torch.cat([J_mean.reshape(B, -1, NUM_PARAMS), J_sc.reshape(B, -1, NUM_PARAMS), Jp], 1)
        return r, J


def exact_m_step(
    model: HandModel,
    pose: torch.Tensor,
    stats: Statistics,
    prior_pose: torch.Tensor,
    prior_weight: float = 1.0,
    iters: int = 2,
    extra_variance: float = 0.0,
) -> tuple[torch.Tensor, SolverInfo]:
    """Gauss-Newton on the expected complete-data negative log-likelihood over the 27 parameters.

    ``pose (B, 27)`` is the start; ``stats`` the E-step's counts, means, scatter; ``prior_pose (B, 27)`` and
    ``prior_weight`` a quadratic pull on the joint angles (radians^-2). Returns the new pose and the solver info.
    """
    objective = ExactObjective(model, stats, prior_pose, prior_weight, extra_variance)

    def residual(x):
        return objective(x, model.state(x, "segments", check=False))

    return gauss_newton(residual, pose, retract_pose, model.lower, model.upper, max_iters=iters, rtol=0.0)


def paper_m_step(
    model: HandModel,
    pose: torch.Tensor,
    stats: Statistics,
    prior_pose: torch.Tensor,
    prior_weight: float = 1.0,
    iters: int = 3,
    tie_ratio: float = 1.5,
    position_scale: float = 0.005,
    count_half: float = 5.0,
) -> tuple[torch.Tensor, SolverInfo]:
    """The paper's M-step: clamp, extract rotations, project onto the feasible poses by Gauss-Newton.

    ``position_scale`` (metres) turns position residuals into units comparable with rotation residuals
    (scaled by each segment's long-axis standard deviation). A segment's weight is ``N / (N + count_half)``, so
    segments without voxels are left to the prior.
    """
    lam, U = segment_shape(model)
    B = pose.shape[0]
    counts = stats.counts
    cov = stats.scatter / counts.clamp(min=1e-9)[..., None, None]
    _, A, _ = clamp_eigenvalues(cov, lam)
    st0 = model.state(pose, check=False)
    allowed = allowed_permutations(lam, CANDIDATE_PERMUTATIONS, tie_ratio)
    R_target = extract_rotations(A, U, st0.T_world_segment[..., :3, :3], allowed)
    m_target = stats.means
    w = (counts / (counts + count_half)).sqrt()  # (B, K)
    w_pos = w / position_scale
    w_rot = w * lam[:, -1].sqrt() / position_scale  # (B, K)

    def residual(x):
        st = model.state(x, "segments", check=False)
        R = st.T_world_segment[..., :3, :3]
        r_pos = w_pos[..., None] * (st.means - m_target)
        J_pos = w_pos[..., None, None] * st.J_means
        r_rot = w_rot[..., None, None] * (R - R_target)  # (B, K, 3 i, 3 a): column a is R e_a
        # d(R e_a) = -[R e_a]_x dw
        J_rot = -(skew(R.transpose(-1, -2)) @ st.J_rotations[:, :, None]) * w_rot[..., None, None, None]
        J_rot = J_rot.transpose(2, 3)  # (B, K, 3 i, 3 a, 27)
        rp, Jp = _prior(x, prior_pose, prior_weight)
        r = torch.cat([r_pos.reshape(B, -1), r_rot.reshape(B, -1), rp], -1)
        J = torch.cat([J_pos.reshape(B, -1, NUM_PARAMS), J_rot.reshape(B, -1, NUM_PARAMS), Jp], 1)
        return r, J

    return gauss_newton(residual, pose, retract_pose, model.lower, model.upper, max_iters=iters, rtol=0.0)
