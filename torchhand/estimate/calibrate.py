"""Hand-shape calibration: the hand's dimensions estimated from voxel frames jointly with their poses.

:func:`calibrate_shape` alternates two steps on K frames of one hand:

1. **Poses**: :func:`torchhand.estimate.ecm.ecm` on the K frames with the current hand (a learnable-shape
   :class:`~torchhand.hand.model.HandModel`), each frame from its previous pose.
2. **Shape and poses together**: with the mixing weights of that ECM fixed, L-BFGS (strong-Wolfe line search,
   ``CalibrationConfig.shape_iters`` iterations) on the shape entries being estimated (``CalibrationConfig.free``)
   and the K poses at once, minimising the observed-data negative log-likelihood of the mixture (the 16 segment
   Gaussians plus the box outlier component, :func:`~torchhand.estimate.mixture.e_step_kn`) over the K frames
   plus the anthropometric prior ``0.5 w (s - s0)^T L (s - s0)``. The segments' means and covariances (the
   moments of their uniformly filled cylinders, plus the ECM's extra variance) are differentiable in the shape
   vector through a learnable-shape :class:`~torchhand.hand.model.HandModel`. The shape is parametrised in
   millimetres, the poses in millimetres and 10 mrad, so that L-BFGS sees like scales; sizes stay at least
   ``min_size``. (A shape-only Newton step on EM's Q function converged far more slowly: a length moves the
   boundary between neighbouring segments, which EM follows only slowly.)

The prior ``N(s0, L^-1)`` is the mean and covariance of :func:`~torchhand.hand.anthropometry.sample_shape_vectors`
draws (published adult hand lengths, breadths, bone proportions and finger breadths), each entry's standard
deviation floored (``CalibrationConfig.prior_floor`` metres, ``angle_floor`` radians for the thumb's orientation,
which the sampler keeps fixed): directions the voxels do not determine (e.g. moving every knuckle and the wrist
together, which the palm's pose absorbs) stay at plausible values.

When the sequence has more frames than asked for, informative ones are picked: farthest-point selection on the
21 joint angles of the starting poses (the most flexed frame first), so the frames span the motion's flexion.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch

from torchhand.errors import ModelError, ShapeError, TorchhandError, check_mask, check_tensor
from torchhand.estimate.ecm import ECMConfig, ECMInfo, check_model_dtype, ecm
from torchhand.estimate.mixture import e_step_kn, outlier_log_density, voxel_features
from torchhand.hand.model import HandModel
from torchhand.hand.shape import SHAPE_VECTOR_SIZE, HandShape
from torchhand.layout import JOINTS, NUM_PARAMS, NUM_SEGMENTS, PALM_T

__all__ = [
    "CalibrationConfig",
    "CalibrationInfo",
    "calibrate_shape",
    "select_frames",
    "shape_prior",
    "CalibrationError",
]

#: the shape entries that are sizes (lengths and radii, and the palm radius): kept at least ``min_size`` metres
_SIZES = [*range(30), 51]
#: the thumb's orientation (radians; the other entries are metres)
_ANGLES = [45, 46, 47]


class CalibrationError(TorchhandError, ValueError):
    """The frames cannot calibrate a hand (no frame with voxels, a frame selection out of range)."""


@dataclass
class CalibrationConfig:
    """Settings of :func:`calibrate_shape`.

    Attributes:
        frames: how many frames to use, K (all when the sequence has fewer; ``None``: all of them).
        rounds: the most pose-shape alternations.
        shape_iters: L-BFGS iterations of the joint shape-and-pose step per round.
        tol: stop when no shape entry moved by more than this in a round (metres / radians).
        prior_weight: the anthropometric prior's weight (1 = the prior as a Gaussian of one observation).
        prior_floor: the prior's standard deviation of every metric entry is at least this (metres).
        angle_floor: ... and of the thumb's orientation angles (radians).
        prior_samples: hands drawn to estimate the prior's mean and covariance (a fixed seed).
        min_size: lengths and radii are kept at least this (metres).
        free: which shape entries are estimated: ``"sizes"`` (the 15 lengths, 15 radii and the palm radius; the
            knuckle positions, wrist and thumb orientation stay the starting hand's) or ``"all"`` (all 52; on
            filled solids the positions trade off against the lengths, e.g. the thumb's base against its
            metacarpal inside the palm's voxels, and the fit finds higher likelihoods at wrong shapes).
        ecm: the pose steps' settings (default ``ECMConfig()``).
    """

    frames: int | None = 10
    rounds: int = 2
    shape_iters: int = 100
    tol: float = 5e-5
    prior_weight: float = 1.0
    prior_floor: float = 1e-3
    angle_floor: float = 0.1
    prior_samples: int = 4096
    min_size: float = 1e-3
    free: str = "sizes"
    ecm: ECMConfig = field(default_factory=ECMConfig)

    def __post_init__(self):
        if self.frames is not None and (int(self.frames) != self.frames or self.frames < 1):
            raise ValueError(f"CalibrationConfig.frames: expected an int >= 1 or None, got {self.frames!r}")
        for name in ("rounds", "shape_iters", "prior_samples"):
            v = getattr(self, name)
            if int(v) != v or v < 1:
                raise ValueError(f"CalibrationConfig.{name}: expected an int >= 1, got {v!r}")
        for name in ("tol", "prior_weight", "min_size"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"CalibrationConfig.{name}: expected a finite number >= 0, got {v!r}")
        if self.free not in ("sizes", "all"):
            raise ValueError(f"CalibrationConfig.free: expected 'sizes' or 'all', got {self.free!r}")
        for name in ("prior_floor", "angle_floor"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"CalibrationConfig.{name}: expected a positive number, got {v!r}")


@dataclass
class CalibrationInfo:
    """What :func:`calibrate_shape` did.

    Attributes:
        frames: ``(K,)`` long, the indices of the frames used (into the sequence).
        poses: ``(K, 27)`` their final poses (with the calibrated hand).
        vector: ``(52,)`` the calibrated shape vector (the model's dtype and device).
        rounds: pose-shape alternations run. converged: the last round moved no entry by more than ``tol``.
        objective: per round the Q function (data + prior) after its shape step, a list of floats.
        ecm: the :class:`~torchhand.estimate.ecm.ECMInfo` of the last pose step.
    """

    frames: torch.Tensor
    poses: torch.Tensor
    vector: torch.Tensor
    rounds: int
    converged: bool
    objective: list[float]
    ecm: ECMInfo


def shape_prior(
    config: CalibrationConfig | None = None, dtype=torch.float64, device=None
) -> tuple[torch.Tensor, torch.Tensor]:
    """The anthropometric prior on shape vectors: mean ``(52,)`` and precision ``(52, 52)``.

    From ``config.prior_samples`` draws of :func:`~torchhand.hand.anthropometry.sample_shape_vectors` (a fixed
    seed, both sexes): their mean and covariance, plus the floors ``prior_floor^2`` (``angle_floor^2`` for the
    thumb's angles) on the diagonal, inverted.
    """
    from torchhand.hand.anthropometry import sample_shape_vectors

    config = config or CalibrationConfig()
    g = torch.Generator().manual_seed(0)
    v, _ = sample_shape_vectors(config.prior_samples, generator=g)
    mean = v.mean(0)
    d = v - mean
    cov = d.T @ d / max(len(v) - 1, 1)
    floor = torch.full((SHAPE_VECTOR_SIZE,), config.prior_floor**2, dtype=v.dtype)
    floor[_ANGLES] = config.angle_floor**2
    precision = torch.linalg.inv(cov + torch.diag(floor))
    precision = 0.5 * (precision + precision.T)
    return mean.to(dtype=dtype, device=device), precision.to(dtype=dtype, device=device)


def select_frames(poses: torch.Tensor, k: int, valid: torch.Tensor | None = None) -> torch.Tensor:
    """``k`` frames of varied flexion: farthest-point selection on the joint angles of ``poses (T, 27)``.

    The first pick is the frame farthest from the mean joint angles, each next one the frame farthest (Euclidean
    distance of the 21 angles) from all picked so far. ``valid (T,)`` bool: only those frames are picked (e.g.
    frames with voxels). Returns ``(min(k, #valid),)`` long indices in increasing order.
    """
    check_tensor(poses, f"T {NUM_PARAMS}", "poses")
    T = poses.shape[0]
    valid = torch.ones(T, dtype=torch.bool, device=poses.device) if valid is None else valid.to(poses.device)
    _check_1d(valid, T, "valid")
    idx = torch.nonzero(valid).flatten()
    if idx.numel() == 0:
        raise CalibrationError("select_frames: no valid frame to pick from")
    q = poses[idx][:, JOINTS].double()
    k = min(int(k), idx.numel())
    if k == idx.numel():
        return idx
    first = int((q - q.mean(0)).norm(dim=-1).argmax())
    picked = [first]
    dist = (q - q[first]).norm(dim=-1)
    for _ in range(k - 1):
        nxt = int(dist.argmax())
        picked.append(nxt)
        dist = torch.minimum(dist, (q - q[nxt]).norm(dim=-1))
    return idx[torch.tensor(sorted(picked), device=idx.device)]


def _check_1d(t: torch.Tensor, n: int, name: str) -> None:
    if t.shape != (n,):
        raise ShapeError(f"{name}: expected shape ({n},), got {tuple(t.shape)}")


def calibrate_shape(
    model: HandModel,
    points: torch.Tensor,
    mask: torch.Tensor,
    poses: torch.Tensor | None = None,
    frames: torch.Tensor | None = None,
    config: CalibrationConfig | None = None,
    shape: HandShape | None = None,
) -> tuple[HandShape, CalibrationInfo]:
    """Estimate the hand's shape (all 52 entries of the shape vector) jointly with the poses of K frames.

    Args:
        model: the hand to start from (its :meth:`~HandModel.hand_shape`, or ``shape``), its side, dtype and
            device. A model built from a URDF has no shape vector: give ``shape``.
        points: ``(T, N, 3)`` voxel centres of one hand's frames, padded; mask: ``(T, N)`` bool. The model's dtype
            and device.
        poses: ``(T, 27)`` starting poses (e.g. the true poses, or a tracking of the sequence with the starting
            hand); ``None``: each frame is initialised without a start
            (:func:`~torchhand.estimate.initialize.initialize`).
        frames: ``(K,)`` indices of the frames to use; default: ``config.frames`` of them picked by
            :func:`select_frames` among the frames with voxels.
        config: :class:`CalibrationConfig`.

    Returns:
        ``(shape, info)``: the calibrated :class:`~torchhand.hand.shape.HandShape` (named ``"calibrated"``) and a
        :class:`CalibrationInfo` (the frames used and their final poses). Runs without autograd recording into
        the caller's graph (the result is detached).

    Raises:
        ShapeError / DTypeError: malformed inputs. CalibrationError: no frame with voxels, or bad ``frames``.
        ModelError: the model has no shape and ``shape`` is not given.
    """
    config = config or CalibrationConfig()
    check_tensor(points, "T N 3", "points")
    T, N = points.shape[:2]
    check_mask(mask, points, "mask")
    check_model_dtype(model, points=points)
    if shape is None:
        shape = model.hand_shape()
        if shape is None:
            raise ModelError("calibrate_shape: the model has no HandShape (built from a URDF); give shape=")
    if poses is not None:
        check_tensor(poses, f"{T} {NUM_PARAMS}", "poses")
        poses = poses.to(dtype=model.dtype, device=points.device)
    dev, dt = points.device, model.dtype
    has_voxels = mask.any(1)
    if not bool(has_voxels.any()):
        raise CalibrationError(f"calibrate_shape: none of the {T} frames has voxels")
    if poses is None:
        from torchhand.estimate.initialize import initialize

        pick = torch.nonzero(has_voxels).flatten() if frames is None else torch.as_tensor(frames, device=dev)
        start = model.rest_pose(T).to(dev)
        fitted, _, _ = initialize(model, points[pick], mask[pick])
        start[pick] = fitted
        poses = start
    if frames is None:
        k = T if config.frames is None else config.frames
        frames = select_frames(poses, k, has_voxels)
    else:
        frames = torch.as_tensor(frames, device=dev).long().flatten()
        if frames.numel() == 0 or int(frames.min()) < 0 or int(frames.max()) >= T:
            raise CalibrationError(f"calibrate_shape: frames must be indices in [0, {T}), got {frames.tolist()}")
    pts, msk = points[frames], mask[frames]
    if not bool(msk.any(1).all()):
        raise CalibrationError("calibrate_shape: a chosen frame has no voxels")
    pose = poses[frames].clone()

    hand = HandModel.from_shape(shape, side=model.side, dtype=dt, learnable_shape=True).to(dev)
    prior_mean, prior_prec = shape_prior(config, dtype=dt, device=dev)
    prior_prec = config.prior_weight * prior_prec
    feats = voxel_features(pts)
    box = outlier_log_density(pts, msk)
    ecm_config = config.ecm
    extra = ecm_config.extra_variance
    lo = torch.full((SHAPE_VECTOR_SIZE,), -math.inf, dtype=dt, device=dev)
    lo[_SIZES] = config.min_size

    free = _SIZES if config.free == "sizes" else list(range(SHAPE_VECTOR_SIZE))
    free_idx = torch.tensor(free, device=dev)
    eye = torch.eye(3, dtype=dt, device=dev)
    count = msk.sum().clamp(min=1).to(dt)
    # the shape in millimetres from the start, the poses' translations in millimetres and angles in 10 mrad (about
    # the same voxel displacement): L-BFGS sees parameters of like scales
    scale = torch.full((NUM_PARAMS,), 1e-2, dtype=dt, device=dev)
    scale[PALM_T] = 1e-3

    def nll(vector, p, lw):
        state = torch.func.functional_call(hand, {"shape_vector": vector}, (p,))
        cov = state.covariances + extra * eye
        L = torch.linalg.cholesky(cov)
        logdet = 2 * torch.log(torch.diagonal(L, dim1=-2, dim2=-1)).sum(-1)
        P = torch.cholesky_inverse(L)
        out = box if lw.shape[-1] == NUM_SEGMENTS + 1 else None
        _, _, loglik = e_step_kn(feats, msk, state.means, P, logdet, lw, out)
        d = vector - prior_mean
        return (-loglik.sum() + 0.5 * d @ prior_prec @ d) / count

    log_w = None
    history: list[float] = []
    converged = False
    rounds = 0
    info = None
    for rounds in range(1, config.rounds + 1):  # noqa: B007
        pose, log_w, info = ecm(hand, pts, msk, pose, log_weights=log_w, config=ecm_config)
        v0 = hand.shape_vector.detach().clone()
        p0 = pose.detach().clone()
        lw = log_w.detach()
        u = torch.zeros(len(free) + p0.numel(), dtype=dt, device=dev, requires_grad=True)

        def unpack(u, v0=v0, p0=p0):
            v = torch.maximum(v0.index_add(0, free_idx, 1e-3 * u[: len(free)]), lo)
            return v, p0 + scale * u[len(free) :].reshape(p0.shape)

        opt = torch.optim.LBFGS(
            [u],
            lr=1.0,
            max_iter=config.shape_iters,
            tolerance_grad=0.0,
            tolerance_change=0.0,
            line_search_fn="strong_wolfe",
        )

        def closure(u=u, unpack=unpack, lw=lw, opt=opt):
            opt.zero_grad()
            f = nll(*unpack(u), lw)
            f.backward()
            return f

        with torch.enable_grad():
            opt.step(closure)
        with torch.no_grad():
            v, p = unpack(u)
            hand.shape_vector.copy_(v)
            pose = hand.clamp(p)
            history.append(float(nll(v, pose, lw)))
        if float((v - v0).abs().max()) <= config.tol:
            converged = True
            break
    with torch.no_grad():
        pose, log_w, info = ecm(hand, pts, msk, pose, log_weights=log_w, config=ecm_config)
    vector = hand.shape_vector.detach().clone()
    out = HandShape.from_vector(vector, name="calibrated")
    return out, CalibrationInfo(frames, pose, vector, rounds, converged, history, info)
