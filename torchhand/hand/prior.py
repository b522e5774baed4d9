"""A pose prior: a mixture of grasp-like modes in joint space, coupled joints, no interpenetration of digits.

The 21 joint angles follow a mixture of :data:`MODES` (open, relaxed, fist, pinch, point, cylindrical and
spherical grasps). Each mode ``m`` is a Gaussian ``N(mu_m, Sigma_m)`` in joint space with a weight ``w_m``
(:attr:`PosePrior.weights`); its covariance is built from the couplings of natural motion:

* a *curl* factor per digit loads on the digit's flexion joints (MCP flexion and PIP; the thumb's CMC and MCP
  flexion and IP), so the joints of one digit bend together; the curl factors of neighbouring fingers are
  correlated (``rho = 0.7`` between neighbours, ``rho^|i - j|`` further apart; 0.3 between thumb and index);
* a *spread* factor loads on the finger abductions (index towards the thumb, ring and little away from it);
* the DIP follows the PIP: ``dip = 2/3 pip + e`` with a small independent ``e`` (:data:`DIP_PER_PIP`).

:meth:`PosePrior.sample` draws a mode, a Gaussian around it, clamps into the model's limits (so a joint at a
limit, such as a straight PIP at 0, carries a point mass there), rejects poses whose
digits interpenetrate (:func:`overlap` above ``tolerance``, 2 mm) and redraws those (batched, at most
``max_rounds`` rounds), and sets the palm: rotation uniform over SO(3) (normalised Gaussian quaternions) or
uniform within a geodesic ball of ``orientation`` radians around ``centre`` (every direction fixed in the hand
then stays within that cone around its direction at the centre rotation), translation ``translation``.

:meth:`PosePrior.energy` is the differentiable negative log-density of the joint angles under the mixture
(``-logsumexp_m [log w_m + log N(q; mu_m, Sigma_m)]``, the Gaussians' normalisation included, the clamping
ignored) plus a soft quadratic penalty beyond the joint limits: the refiner can add it to its objective.

:func:`overlap` is the interpenetration check of the sampler, public and batched: every pair of the model's
solid cylinders (:meth:`~torchhand.hand.model.HandModel.cylinders`) that belong to *different digits* is treated
as a capsule pair; the penetration depth is ``r_a + r_b - d``, ``d`` the closest distance between the cylinders'
axis segments. Left out, by construction: the palm's cylinders (every digit is attached to the palm, and a
curled fingertip resting on the palm is a contact, not an interpenetration), pairs within one digit (they meet
at their joints), and the thumb's metacarpal against the index's proximal phalanx (both sit at the palm's radial
edge and touch when the thumb rests beside the index). Neighbouring fingers' proximal phalanges are kept: they
sit side by side at the knuckles without overlap by more than the tolerance.

All random numbers are drawn on the CPU in float64 from the given ``torch.Generator`` (or torch's global one),
so samples depend only on the generator's state, not on the model's device; the result comes in the model's
dtype and on its device.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from torchhand import so3
from torchhand.errors import DeviceError, DTypeError, TorchhandError, check_tensor
from torchhand.hand import motions
from torchhand.layout import DIGITS, JOINT_NAMES, JOINTS, NUM_JOINTS, NUM_PALM, NUM_PARAMS, PALM_R, PALM_T

__all__ = [
    "MODES",
    "DIP_PER_PIP",
    "OVERLAP_TOLERANCE",
    "SampleInfo",
    "PosePrior",
    "overlap",
    "digit_pairs",
    "segment_distance",
    "uniform_rotations",
    "cone_rotations",
    "sample",
    "energy",
]

#: the prior's modes, in the order of its tables
MODES = ("open", "relaxed", "fist", "pinch", "point", "cylindrical", "spherical")
#: the DIP angle per PIP angle of the coupling
DIP_PER_PIP = 2.0 / 3.0
#: penetration depth (m) beyond which :meth:`PosePrior.sample` rejects a pose
OVERLAP_TOLERANCE = 0.002

_J = {n: i for i, n in enumerate(JOINT_NAMES)}  # joint name -> index in the 21 joint angles
_FINGERS = DIGITS[1:]

# Mode means not among the named poses of motions, by joint name (unnamed joints 0); each DIP 2/3 of its PIP.
_RELAXED = {"thumb_cmc_abd": 0.3, "thumb_cmc_flex": 0.2, "thumb_mcp_flex": 0.2, "thumb_ip": 0.2,
            "index_mcp_abd": 0.05, "ring_mcp_abd": -0.05, "little_mcp_abd": -0.1,
            **{f"{f}_mcp_flex": 0.25 + 0.08 * i for i, f in enumerate(_FINGERS)},
            **{f"{f}_pip": 0.35 + 0.1 * i for i, f in enumerate(_FINGERS)}}  # fmt: skip
_CYLINDRICAL = {"thumb_cmc_abd": 0.75, "thumb_cmc_flex": 0.35, "thumb_mcp_flex": 0.3, "thumb_ip": 0.3,
                **{f"{f}_mcp_flex": 0.8 for f in _FINGERS}, **{f"{f}_pip": 1.05 for f in _FINGERS}}  # fmt: skip
_SPHERICAL = {"thumb_cmc_abd": 0.7, "thumb_cmc_flex": 0.3, "thumb_mcp_flex": 0.25, "thumb_ip": 0.25,
              "index_mcp_abd": 0.2, "ring_mcp_abd": -0.15, "little_mcp_abd": -0.3,
              **{f"{f}_mcp_flex": 0.5 for f in _FINGERS}, **{f"{f}_pip": 0.8 for f in _FINGERS}}  # fmt: skip
# The named poses of motions lay the thumb across the fingers (fist, point) or press it onto the index (pinch),
# a few mm into them; the prior's means abduct the thumb's CMC further, by these offsets (rad), to clear them.
_THUMB_CLEARANCE = {"fist": 0.25, "pinch": 0.25, "point": 0.15}
#: mode -> (weight, spread scale)
_MODE_WEIGHT_SPREAD = {"open": (0.15, 0.8), "relaxed": (0.25, 1.3), "fist": (0.12, 0.6), "pinch": (0.12, 0.6),
                       "point": (0.1, 0.6), "cylindrical": (0.13, 0.8), "spherical": (0.13, 0.8)}  # fmt: skip
# base standard deviations (rad) per joint kind; the DIP's is that of its residual e
_SPREAD = {"abd": 0.06, "flex": 0.16, "dip": 0.05}
_CURL_LOADING = 0.8
_SPREAD_LOADING = 0.7
_NEIGHBOUR_RHO = 0.7
_THUMB_INDEX_RHO = 0.3
_LIMIT_SIGMA = 0.02  # rad: the soft limit penalty (q - limit)^2 / (2 sigma^2) beyond a limit


def _kind(name: str) -> str:
    if name.endswith("_dip"):
        return "dip"
    return "abd" if name.endswith("_abd") else "flex"


def _with_dip(angles: dict[str, float]) -> dict[str, float]:
    out = dict(angles)
    for f in _FINGERS:
        out.setdefault(f"{f}_dip", DIP_PER_PIP * out.get(f"{f}_pip", 0.0))
    return out


def _vector(angles: dict[str, float]) -> torch.Tensor:
    v = torch.zeros(NUM_JOINTS, dtype=torch.float64)
    for k, a in angles.items():
        v[_J[k]] = a
    return v


def _loadings() -> torch.Tensor:
    """``C (21, 21 + 6)``: each joint's loading on 21 independent normals, 5 digit curls and 1 spread.

    Rows have unit norm, so ``C C^T`` is a correlation matrix (positive definite: every row keeps an independent
    part). The curl factors are correlated through the Cholesky factor of their correlation matrix.
    """
    corr = torch.eye(len(DIGITS), dtype=torch.float64)
    for i in range(1, len(DIGITS)):
        for j in range(1, len(DIGITS)):
            corr[i, j] = _NEIGHBOUR_RHO ** abs(i - j)
    corr[0, 1] = corr[1, 0] = _THUMB_INDEX_RHO
    corr[0, 2:] = corr[2:, 0] = _THUMB_INDEX_RHO * _NEIGHBOUR_RHO ** torch.arange(1, len(DIGITS) - 1)
    L = torch.linalg.cholesky(corr)
    C = torch.zeros(NUM_JOINTS, NUM_JOINTS + len(DIGITS) + 1, dtype=torch.float64)
    spread_sign = {"index": 1.0, "middle": 0.0, "ring": -1.0, "little": -1.0}
    for i, name in enumerate(JOINT_NAMES):
        digit = DIGITS.index(name.split("_", 1)[0])
        kind = _kind(name)
        a = 0.0
        if kind == "flex":
            a = _CURL_LOADING
            C[i, NUM_JOINTS : NUM_JOINTS + len(DIGITS)] = a * L[digit]
        elif kind == "abd" and digit > 0 and spread_sign[DIGITS[digit]] != 0.0:
            a = _SPREAD_LOADING
            C[i, -1] = a * spread_sign[DIGITS[digit]]
        C[i, i] = math.sqrt(1.0 - a * a)
    return C


def _dip_map() -> torch.Tensor:
    """``P (21, 21)``: ``q = P y``, identity except ``q_dip = y_dip + 2/3 y_pip`` for each finger."""
    P = torch.eye(NUM_JOINTS, dtype=torch.float64)
    for f in _FINGERS:
        P[_J[f"{f}_dip"], _J[f"{f}_pip"]] = DIP_PER_PIP
    return P


@dataclass
class SampleInfo:
    """What :meth:`PosePrior.sample` did.

    Attributes:
        rejected: draws rejected for interpenetration, over all rounds (the accepted ``n`` not counted).
        rounds: rounds of drawing (1: nothing was redrawn).
        remaining: samples still beyond the tolerance after ``max_rounds`` rounds (kept, flagged in ``bad``).
        bad: ``(n,)`` bool, those samples.
        modes: ``(n,)`` long, the mode index (into :data:`MODES`) each sample was drawn from.
    """

    rejected: int
    rounds: int
    remaining: int
    bad: torch.Tensor
    modes: torch.Tensor

    @property
    def rejection_rate(self) -> float:
        """Rejected draws per draw: ``rejected / (rejected + n)``."""
        n = int(self.bad.numel())
        return self.rejected / max(self.rejected + n, 1)


# ---------------------------------------------------------------------------------------------- geometry
def segment_distance(p0: torch.Tensor, p1: torch.Tensor, q0: torch.Tensor, q1: torch.Tensor) -> torch.Tensor:
    """Closest distance ``(...)`` between the segments ``p0 p1`` and ``q0 q1``, all ``(..., 3)`` (broadcast).

    The closest points ``p0 + s (p1 - p0)``, ``q0 + t (q1 - q0)`` minimise the squared distance over
    ``s, t`` in ``[0, 1]``: ``s`` from the unconstrained solution clamped, ``t`` for that ``s`` clamped, ``s``
    again for that ``t`` clamped (exact for a convex quadratic on the unit square). Degenerate (zero-length or
    parallel) segments are handled by the clamps.
    """
    d1, d2, r = p1 - p0, q1 - q0, p0 - q0
    a = (d1 * d1).sum(-1)
    e = (d2 * d2).sum(-1)
    b = (d1 * d2).sum(-1)
    c = (d1 * r).sum(-1)
    f = (d2 * r).sum(-1)
    tiny = torch.finfo(a.dtype).tiny
    denom = a * e - b * b
    s = torch.where(denom > 1e-12 * (a * e).clamp(min=tiny), (b * f - c * e) / denom.clamp(min=tiny), 0.0)
    s = s.clamp(0.0, 1.0)
    t = ((b * s + f) / e.clamp(min=tiny)).clamp(0.0, 1.0)
    s = ((b * t - c) / a.clamp(min=tiny)).clamp(0.0, 1.0)
    gap = r + s[..., None] * d1 - t[..., None] * d2
    return gap.norm(dim=-1)


def digit_pairs(model) -> tuple[torch.Tensor, torch.Tensor]:
    """Indices ``(a, b)``, each ``(Q,)`` long, of the cylinder pairs :func:`overlap` checks (see the module doc).

    Pairs of cylinders of different digits, none of the palm, without thumb metacarpal / index proximal.
    """
    seg = model.cylinder_segment.detach().cpu()
    digit = torch.where(seg > 0, (seg - 1) // 3, -1)
    P = int(seg.numel())
    a, b = torch.triu_indices(P, P, offset=1)
    keep = (digit[a] >= 0) & (digit[b] >= 0) & (digit[a] != digit[b])
    thumb_meta, index_prox = 1, 4  # segment indices in SEGMENT_NAMES
    touching = ((seg[a] == thumb_meta) & (seg[b] == index_prox)) | ((seg[a] == index_prox) & (seg[b] == thumb_meta))
    keep &= ~touching
    return a[keep].to(model.device), b[keep].to(model.device)


def overlap(model, poses: torch.Tensor) -> torch.Tensor:
    """The worst penetration depth ``(...)`` (metres, ``>= 0``) between digits of poses ``(..., 27)``.

    ``max(0, max over pairs of r_a + r_b - segment_distance)`` over the cylinder pairs of :func:`digit_pairs`;
    0 when no two digits' solids meet. In the model's dtype and on its device.
    """
    check_tensor(poses, "... 27", "poses")
    start, end, radius, _ = model.cylinders(poses)
    a, b = digit_pairs(model)
    d = segment_distance(start[..., a, :], end[..., a, :], start[..., b, :], end[..., b, :])
    depth = (radius[a] + radius[b]) - d
    return depth.amax(-1).clamp(min=0.0)


# ---------------------------------------------------------------------------------------------- rotations
def _quaternion_to_axis_angle(q: torch.Tensor) -> torch.Tensor:
    q = q / q.norm(dim=-1, keepdim=True)
    q = torch.where(q[..., :1] < 0, -q, q)  # w >= 0: angle in [0, pi]
    v = q[..., 1:]
    s = v.norm(dim=-1, keepdim=True)
    angle = 2.0 * torch.atan2(s, q[..., :1])
    scale = torch.where(s > 1e-12, angle / s.clamp(min=1e-300), 2.0)  # small angles: 2 v
    return v * scale


def uniform_rotations(n: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """``n`` axis-angle vectors ``(n, 3)`` (float64, CPU) uniform over SO(3): normalised Gaussian quaternions."""
    q = torch.randn(n, 4, generator=generator, dtype=torch.float64)
    return _quaternion_to_axis_angle(q)


def cone_rotations(
    n: int, angle: float, centre: torch.Tensor | None = None, generator: torch.Generator | None = None
) -> torch.Tensor:
    """``n`` axis-angle vectors ``(n, 3)`` (float64, CPU) uniform (Haar) within ``angle`` rad of ``centre``.

    ``R = R_centre exp(theta u)``: ``u`` uniform on the sphere, ``theta`` in ``[0, angle]`` with the SO(3)
    density ``(1 - cos theta) / pi`` restricted there (inverse CDF of ``theta - sin theta``, by bisection).
    Every direction fixed in the hand stays within ``angle`` of where ``R_centre`` puts it.
    """
    alpha = min(float(angle), math.pi)
    u = torch.randn(n, 3, generator=generator, dtype=torch.float64)
    u = u / u.norm(dim=-1, keepdim=True)
    target = torch.rand(n, generator=generator, dtype=torch.float64) * (alpha - math.sin(alpha))
    lo, hi = torch.zeros(n, dtype=torch.float64), torch.full((n,), alpha, dtype=torch.float64)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        below = (mid - torch.sin(mid)) < target
        lo, hi = torch.where(below, mid, lo), torch.where(below, hi, mid)
    omega = 0.5 * (lo + hi)[:, None] * u
    if centre is None:
        return omega
    c = torch.as_tensor(centre, dtype=torch.float64).reshape(3)
    return so3.log(so3.exp(c) @ so3.exp(omega))


# ---------------------------------------------------------------------------------------------- prior
class PosePrior:
    """The mixture of :data:`MODES` for one hand model (its limits and named poses); see the module doc.

    Tables (float64, CPU; :meth:`energy` casts them to the pose's dtype and device):

    Attributes:
        means: ``(M, 21)`` the modes' mean joint angles (within the model's limits).
        scale_tril: ``(M, 21, 21)`` Cholesky factors of the modes' covariances ``Sigma_m``.
        weights: ``(M,)`` the mode weights, summing to 1.
        lower, upper: ``(21,)`` the model's joint limits.
    """

    def __init__(self, model, spread: float = 1.0):
        if not (isinstance(spread, (int, float)) and math.isfinite(spread) and spread > 0):
            raise TorchhandError(f"spread: expected a positive number, got {spread!r}")
        self.model = model
        self.lower = model.lower[JOINTS].detach().to("cpu", torch.float64)
        self.upper = model.upper[JOINTS].detach().to("cpu", torch.float64)
        extra = {"relaxed": _RELAXED, "cylindrical": _CYLINDRICAL, "spherical": _SPHERICAL}
        means = []
        for m in MODES:
            if m in extra:
                q = _vector(_with_dip(extra[m]))
            else:
                q = motions.named_pose(model, m).detach().to("cpu", torch.float64)[JOINTS]
                q[_J["thumb_cmc_abd"]] += _THUMB_CLEARANCE.get(m, 0.0)
            means.append(torch.minimum(torch.maximum(q, self.lower), self.upper))
        self.means = torch.stack(means)
        base = torch.tensor([_SPREAD[_kind(n)] for n in JOINT_NAMES], dtype=torch.float64)
        C, P = _loadings(), _dip_map()
        self._factors = []  # (M, 21, Z): q = mu + A z
        for m in MODES:
            s = spread * _MODE_WEIGHT_SPREAD[m][1] * base
            self._factors.append(P @ (s[:, None] * C))
        self._factors = torch.stack(self._factors)
        cov = self._factors @ self._factors.transpose(-1, -2)
        self.scale_tril = torch.linalg.cholesky(cov)
        w = torch.tensor([_MODE_WEIGHT_SPREAD[m][0] for m in MODES], dtype=torch.float64)
        self.weights = w / w.sum()

    # -------------------------------------------------------------- sampling
    def sample_joints(self, n: int, generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Joint angles ``(n, 21)`` (float64, CPU, clamped into the limits) and their modes ``(n,)``."""
        u = torch.rand(n, generator=generator, dtype=torch.float64)
        modes = torch.searchsorted(self.weights.cumsum(0), u, right=True).clamp(max=len(MODES) - 1)
        z = torch.randn(n, self._factors.shape[-1], generator=generator, dtype=torch.float64)
        q = self.means[modes] + (self._factors[modes] @ z[:, :, None]).squeeze(-1)
        return torch.minimum(torch.maximum(q, self.lower), self.upper), modes

    def sample(
        self,
        n: int,
        generator: torch.Generator | None = None,
        orientation: str | float = "uniform",
        centre=None,
        translation=None,
        tolerance: float = OVERLAP_TOLERANCE,
        max_rounds: int = 50,
        return_info: bool = False,
    ):
        """``n`` poses ``(n, 27)`` from the prior, in the model's dtype and on its device.

        Args:
            n: number of samples, ``>= 0``.
            generator: a CPU ``torch.Generator`` (default torch's global one).
            orientation: ``"uniform"`` (over SO(3)), ``"fixed"`` (``centre``, default identity) or a cone angle
                in radians: rotations within that geodesic distance of ``centre`` (:func:`cone_rotations`).
            centre: ``(3,)`` axis-angle of the cone's centre (and of ``"fixed"``); default the identity.
            translation: ``(3,)`` the palm centre (metres); default the origin.
            tolerance: penetration depth (m) beyond which a draw is rejected and redrawn (:func:`overlap`).
            max_rounds: at most this many rounds of drawing; draws still beyond the tolerance are kept and
                reported (``info.bad``).
            return_info: also return a :class:`SampleInfo`.

        Returns:
            poses ``(n, 27)``, or ``(poses, info)`` with ``return_info``.
        """
        n = _count(n)
        if generator is not None and generator.device.type != "cpu":
            raise DeviceError(f"generator: expected a CPU torch.Generator, got one on {generator.device}")
        if isinstance(max_rounds, bool) or not isinstance(max_rounds, int) or max_rounds < 1:
            raise TorchhandError(f"max_rounds: expected an integer >= 1, got {max_rounds!r}")
        model = self.model
        joints, modes = self.sample_joints(n, generator)
        poses = torch.zeros(n, NUM_PARAMS, dtype=torch.float64)
        poses[:, JOINTS] = joints

        def depth(p64: torch.Tensor) -> torch.Tensor:
            with torch.no_grad():
                return overlap(model, p64.to(model.device, model.dtype)).to("cpu", torch.float64)

        bad = depth(poses) > tolerance
        rejected, rounds = 0, 1
        while bool(bad.any()) and rounds < max_rounds:
            idx = bad.nonzero().squeeze(-1)
            rejected += int(idx.numel())
            new, new_modes = self.sample_joints(int(idx.numel()), generator)
            poses[idx, NUM_PALM:] = new
            modes[idx] = new_modes
            bad[idx] = depth(poses[idx]) > tolerance
            rounds += 1
        poses[:, PALM_R] = _orientations(n, orientation, centre, generator)
        if translation is not None:
            t = torch.as_tensor(translation, dtype=torch.float64)
            check_tensor(t, "3", "translation")
            poses[:, PALM_T] = t
        out = poses.to(model.device, model.dtype)
        if not return_info:
            return out
        remaining = int(bad.sum())
        return out, SampleInfo(rejected, rounds, remaining, bad.to(model.device), modes.to(model.device))

    # -------------------------------------------------------------- density
    def energy(self, pose: torch.Tensor) -> torch.Tensor:
        """Negative log-density ``(...)`` of the joint angles of poses ``(..., 27)``, differentiable.

        ``-logsumexp_m [log w_m - 1/2 |L_m^-1 (q - mu_m)|^2 - log det L_m - 21/2 log 2 pi]`` plus
        ``sum_j [(lower_j - q_j)_+^2 + (q_j - upper_j)_+^2] / (2 sigma^2)``, ``sigma = 0.02`` rad. The palm
        columns do not enter (the orientation prior is uniform). In the pose's dtype and on its device.
        """
        check_tensor(pose, "... 27", "pose")
        if not pose.is_floating_point():
            raise DTypeError(f"pose: expected a floating-point tensor, got {pose.dtype}")
        kw = {"dtype": pose.dtype, "device": pose.device}
        q = pose[..., JOINTS]
        mu, L = self.means.to(**kw), self.scale_tril.to(**kw)
        diff = q[..., None, :] - mu  # (..., M, 21)
        Lb = L.expand(*diff.shape[:-1], NUM_JOINTS, NUM_JOINTS)
        white = torch.linalg.solve_triangular(Lb, diff[..., None], upper=False).squeeze(-1)
        logdet = torch.diagonal(L, dim1=-2, dim2=-1).log().sum(-1)
        logp = (self.weights.to(**kw).log() - 0.5 * (white * white).sum(-1) - logdet
                - 0.5 * NUM_JOINTS * math.log(2.0 * math.pi))  # fmt: skip
        lo, hi = self.lower.to(**kw), self.upper.to(**kw)
        beyond = (lo - q).clamp(min=0.0) ** 2 + (q - hi).clamp(min=0.0) ** 2
        return -torch.logsumexp(logp, dim=-1) + beyond.sum(-1) / (2.0 * _LIMIT_SIGMA**2)

    def log_prob(self, pose: torch.Tensor) -> torch.Tensor:
        """``-energy(pose)``: ``(...)``."""
        return -self.energy(pose)

    def mode_poses(self) -> torch.Tensor:
        """The modes' means as poses ``(M, 27)`` (palm at the origin, unrotated), the model's dtype and device."""
        p = torch.zeros(len(MODES), NUM_PARAMS, dtype=torch.float64)
        p[:, JOINTS] = self.means
        return p.to(self.model.device, self.model.dtype)

    def overlap(self, poses: torch.Tensor) -> torch.Tensor:
        """:func:`overlap` with this prior's model: ``(...)`` metres."""
        return overlap(self.model, poses)


def _count(n) -> int:
    if isinstance(n, bool) or not isinstance(n, int) or n < 0:
        raise TorchhandError(f"n: expected an integer >= 0, got {n!r}")
    return n


def _orientations(n: int, orientation, centre, generator) -> torch.Tensor:
    if isinstance(orientation, str):
        if orientation == "uniform":
            return uniform_rotations(n, generator)
        if orientation == "fixed":
            c = torch.zeros(3, dtype=torch.float64) if centre is None else torch.as_tensor(centre, dtype=torch.float64)
            return c.reshape(1, 3).expand(n, 3).clone()
        raise TorchhandError(f"orientation: expected 'uniform', 'fixed' or a cone angle, got {orientation!r}")
    if isinstance(orientation, bool) or not isinstance(orientation, (int, float)) or not (orientation >= 0):
        raise TorchhandError(f"orientation: expected 'uniform', 'fixed' or a cone angle >= 0, got {orientation!r}")
    return cone_rotations(n, float(orientation), centre, generator)


def sample(model, n: int, generator: torch.Generator | None = None, **kwargs):
    """``PosePrior(model).sample(n, generator, **kwargs)``: poses ``(n, 27)`` (see :meth:`PosePrior.sample`)."""
    return PosePrior(model).sample(n, generator, **kwargs)


def energy(pose: torch.Tensor, prior: PosePrior) -> torch.Tensor:
    """``prior.energy(pose)``: ``(...)`` for poses ``(..., 27)``."""
    return prior.energy(pose)
