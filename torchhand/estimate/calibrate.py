"""Hand-shape calibration: the hand's dimensions estimated from voxel frames jointly with their poses.

:func:`calibrate_shape` fits the free entries of the shape vector (by default the 15 lengths, 15 radii and the
palm radius) and the poses of K frames of varied flexion (:func:`select_frames`) to what
``CalibrationConfig.data_term`` names: the voxel grid's occupancy by the union of the hand's solid cylinders
(``"occupancy"``, the default: L-BFGS on the cells' cross-entropy, :func:`occupancy_cells`, :func:`cylinder_sdf`,
:func:`occupancy_cross_entropy`), the mixture's likelihood in rounds with pose ECM (``"mixture"``), or both in
turn; plus the anthropometric prior of :func:`shape_prior`. :func:`track_and_calibrate` tracks a sequence first
and calibrates from the tracked poses (``torchhand calibrate``, ``torchhand track --calibrate``).

The walk-through, the objectives in detail and the measured accuracy (with the commands that measured it):
``docs/calibration.md``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import torch

from torchhand.errors import ModelError, ShapeError, TorchhandError, check_mask, check_tensor
from torchhand.estimate.em import ECMConfig, ECMInfo, check_model_dtype, ecm
from torchhand.estimate.likelihood import background_log_density, estimate_voxel_size, gaussian_precisions
from torchhand.estimate.mixture import e_step_kn, voxel_features
from torchhand.estimate.occupancy import nearest_cylinders, occupancy_cells, occupancy_cross_entropy, union_sdf
from torchhand.estimate.track_config import TrackConfig
from torchhand.estimate.tracker import track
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
    "DATA_TERMS",
    "track_and_calibrate",
]

#: the shape entries that are sizes (lengths and radii, and the palm radius): kept at least ``min_size`` metres
_SIZES = [*range(30), 51]
#: the occupancy stage's angle unit (radians per L-BFGS unit; shape and palm position in millimetres): it sets
#: L-BFGS's first steps (measured against 3, 10 and 100 mrad in docs/calibration.md)
OCCUPANCY_ANGLE_UNIT = 0.03
#: what :func:`calibrate_shape` fits the shape to (``CalibrationConfig.data_term``)
DATA_TERMS = ("occupancy", "mixture", "both")
#: the thumb's orientation (radians; the other entries are metres)
_ANGLES = [45, 46, 47]


class CalibrationError(TorchhandError, ValueError):
    """The frames cannot calibrate a hand (no frame with voxels, a frame selection out of range)."""


@dataclass
class CalibrationConfig:
    """Settings of :func:`calibrate_shape`.

    Attributes:
        frames: how many frames to use, K (all when the sequence has fewer; ``None``: all of them).
        data_term: what the shape is fitted to: ``"occupancy"`` (the grid cells' occupancy by the union of solid
            cylinders, from the given poses; the default), ``"mixture"`` (the pose-ECM / mixture-likelihood rounds)
            or ``"both"`` (the mixture rounds, then the occupancy stage from their result).
        rounds: the most pose-shape alternations of the mixture rounds.
        shape_iters: L-BFGS iterations of the mixture rounds' joint shape-and-pose step per round.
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
        ecm: the pose steps' settings; ``None``: ``ECMConfig()``, and in :func:`track_and_calibrate` the tracking's
            ``TrackConfig.ecm``.
        occupancy_iters: L-BFGS iterations of the occupancy stage on the shape and the K poses (300: from poses
            tracked with the default hand a phalanx trade-off needs them; from the true poses 100 are enough).
        occupancy_softness: the occupancy's logistic scale (metres): a cell at signed distance ``d`` from the
            cylinders is predicted occupied with probability ``sigmoid(-d / occupancy_softness)``.
        occupancy_band: empty cells within this many cells (Chebyshev distance) of an occupied one are used.
        occupancy_cylinders: each cell's distance is to its this many nearest cylinders (chosen once, at the
            start of the stage; the union's distance is their minimum).
        occupancy_outliers: the fraction ``eps`` of cells whose label may be wrong (clutter voxels, holes): the
            predicted occupancy is ``eps + (1 - 2 eps) sigmoid(-d / softness)`` (:func:`occupancy_cross_entropy`).
        voxel_size: the grid's spacing for the occupancy stage (metres); ``None``: ``ecm.voxel_size`` when it is a
            number, else estimated from the voxels (:func:`~torchhand.estimate.likelihood.estimate_voxel_size`, the
            median over the K frames).
    """

    frames: int | None = 10
    data_term: str = "occupancy"
    rounds: int = 2
    shape_iters: int = 100
    tol: float = 5e-5
    prior_weight: float = 1.0
    prior_floor: float = 1e-3
    angle_floor: float = 0.1
    prior_samples: int = 4096
    min_size: float = 1e-3
    free: str = "sizes"
    ecm: ECMConfig | None = None
    occupancy_iters: int = 300
    occupancy_softness: float = 1e-3
    occupancy_band: int = 1
    occupancy_cylinders: int = 3
    occupancy_outliers: float = 1e-3
    voxel_size: float | None = None

    def __post_init__(self):
        if self.frames is not None and (int(self.frames) != self.frames or self.frames < 1):
            raise ValueError(f"CalibrationConfig.frames: expected an int >= 1 or None, got {self.frames!r}")
        checks = [(n, "an int >= 1", lambda v: int(v) == v and v >= 1) for n in _COUNTS]
        checks += [(n, "a finite number >= 0", lambda v: math.isfinite(v) and v >= 0) for n in _AMOUNTS]
        checks += [(n, "a positive number", lambda v: math.isfinite(v) and v > 0) for n in _SCALES]
        checks += [("occupancy_outliers", "a number in [0, 0.5)", lambda v: 0 <= v < 0.5)]
        for name, what, ok in checks:
            if not ok(getattr(self, name)):
                raise ValueError(f"CalibrationConfig.{name}: expected {what}, got {getattr(self, name)!r}")
        if self.free not in ("sizes", "all"):
            raise ValueError(f"CalibrationConfig.free: expected 'sizes' or 'all', got {self.free!r}")
        if self.data_term not in DATA_TERMS:
            raise ValueError(f"CalibrationConfig.data_term: expected one of {DATA_TERMS}, got {self.data_term!r}")
        if self.ecm is not None and not isinstance(self.ecm, ECMConfig):
            raise ValueError(f"CalibrationConfig.ecm: expected None or an ECMConfig, got {type(self.ecm).__name__}")
        if self.voxel_size is not None and not (math.isfinite(self.voxel_size) and self.voxel_size > 0):
            raise ValueError(
                f"CalibrationConfig.voxel_size: expected a positive number or None, got {self.voxel_size!r}"
            )


#: the checks of :class:`CalibrationConfig`: counts (ints >= 1), amounts (>= 0), scales (> 0)
_COUNTS = ("rounds", "shape_iters", "prior_samples", "occupancy_iters", "occupancy_band", "occupancy_cylinders")
_AMOUNTS = ("tol", "prior_weight", "min_size")
_SCALES = ("prior_floor", "angle_floor", "occupancy_softness")


@dataclass
class CalibrationInfo:
    """What :func:`calibrate_shape` did.

    Attributes:
        frames: ``(K,)`` long, the indices of the frames used (into the sequence).
        poses: ``(K, 27)`` their final poses (with the calibrated hand).
        vector: ``(52,)`` the calibrated shape vector (the model's dtype and device).
        rounds: mixture rounds run (0 with ``data_term="occupancy"``). converged: the last stage's last step (a
            mixture round, or the occupancy stage's last L-BFGS iteration) moved no entry by more than ``tol``.
        objective: per mixture round its objective (data + prior, per voxel) after its shape step, floats.
        ecm: the :class:`~torchhand.estimate.em.ECMInfo` of the last pose step.
        occupancy: the occupancy stage's objective (mean cross-entropy per cell plus the prior) before and after
            it, ``[before, after]`` (empty without that stage).
    """

    frames: torch.Tensor
    poses: torch.Tensor
    vector: torch.Tensor
    rounds: int
    converged: bool
    objective: list[float]
    ecm: ECMInfo
    occupancy: list[float] = field(default_factory=list)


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
    """Estimate the hand's shape (the entries ``config.free`` names) jointly with the poses of K frames, fitted to
    ``config.data_term`` (by default the voxel grid's occupancy; see the module's docstring).

    Args:
        model: the hand to start from (its :meth:`~HandModel.hand_shape`, or ``shape``), its side, dtype and
            device. A model built from a URDF has no shape vector: give ``shape``.
        points: ``(T, N, 3)`` voxel centres of one hand's frames, padded; mask: ``(T, N)`` bool. The model's dtype
            and device.
        poses: ``(T, 27)`` starting poses (e.g. the true poses, or a tracking of the sequence with the starting
            hand); ``None``: each frame is initialised without a start
            (:func:`~torchhand.estimate.initialization.initialize`).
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
        from torchhand.estimate.initialization import initialize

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
    ecm_config = config.ecm or ECMConfig()
    voxel_size = estimate_voxel_size(pts, msk) if ecm_config.voxel_size is None else ecm_config.voxel_size
    background = background_log_density(pts, msk, ecm_config.density, voxel_size)  # the fit's own background
    extra = ecm_config.extra_variance
    lo = torch.full((SHAPE_VECTOR_SIZE,), -math.inf, dtype=dt, device=dev)
    lo[_SIZES] = config.min_size

    free = _SIZES if config.free == "sizes" else list(range(SHAPE_VECTOR_SIZE))
    free_idx = torch.tensor(free, device=dev)
    count = msk.sum().clamp(min=1).to(dt)
    # the shape in millimetres from the start, the poses' translations in millimetres and angles in 10 mrad (about
    # the same voxel displacement): L-BFGS sees parameters of like scales
    scale = torch.full((NUM_PARAMS,), 1e-2, dtype=dt, device=dev)
    scale[PALM_T] = 1e-3

    def nll(vector, p, lw):
        state = torch.func.functional_call(hand, {"shape_vector": vector}, (p,))
        P, logdet = gaussian_precisions(state.covariances, extra)
        out = background if lw.shape[-1] == NUM_SEGMENTS + 1 else None
        _, _, loglik = e_step_kn(feats, msk, state.means, P, logdet, lw, out)
        d = vector - prior_mean
        return (-loglik.sum() + 0.5 * d @ prior_prec @ d) / count

    log_w = None
    history: list[float] = []
    converged = False
    rounds = 0
    info = None
    mixture_rounds = 0 if config.data_term == "occupancy" else config.rounds
    for rounds in range(1, mixture_rounds + 1):  # noqa: B007
        pose, log_w, info = ecm(hand, pts, msk, pose, log_weights=log_w, config=ecm_config)
        v0 = hand.shape_vector.detach().clone()
        p0 = pose.detach().clone()
        lw = log_w.detach()
        u = torch.zeros(len(free) + p0.numel(), dtype=dt, device=dev, requires_grad=True)

        def unpack(u, v0=v0, p0=p0):
            v = torch.maximum(v0.index_add(0, free_idx, 1e-3 * u[: len(free)]), lo)
            return v, p0 + scale * u[len(free) :].reshape(p0.shape)

        opt = _lbfgs(u, config.shape_iters)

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
    occupancy: list[float] = []
    if config.data_term != "mixture":
        pose, occupancy, converged = _occupancy_stage(
            hand, pts, msk, pose, config, ecm_config, prior_mean, prior_prec, free_idx, lo
        )
    with torch.no_grad():
        pose, log_w, info = ecm(hand, pts, msk, pose, log_weights=log_w, config=ecm_config)
    vector = hand.shape_vector.detach().clone()
    out = HandShape.from_vector(vector, name="calibrated")
    return out, CalibrationInfo(frames, pose, vector, rounds, converged, history, info, occupancy)


def track_and_calibrate(
    model: HandModel,
    points: torch.Tensor,
    mask: torch.Tensor,
    init_pose: torch.Tensor | None = None,
    *,
    init_keypoints: torch.Tensor | None = None,
    init: str | None = None,
    config: TrackConfig | None = None,
    camera_centers: torch.Tensor | None = None,
    calibration: CalibrationConfig | None = None,
    shape: HandShape | None = None,
) -> tuple[HandShape, CalibrationInfo]:
    """Track one sequence with ``model``, then calibrate the hand's shape from the tracked poses
    (:func:`calibrate_shape`): what ``torchhand calibrate`` and ``torchhand track --calibrate`` do.

    Args:
        model, points, mask, init_pose, init_keypoints, init, config, camera_centers: as for
            :func:`~torchhand.estimate.tracker.track`, one sequence: ``points (1, T, N, 3)``, ``mask (1, T, N)``.
        calibration: the settings of :func:`calibrate_shape` (default ``CalibrationConfig()``: 10 frames); its
            ``ecm`` None means ``config.ecm``, the tracking's ECM settings.
        shape: the hand to start from (``None``: the model's; a model built from a URDF needs it).

    Returns:
        ``(shape, info)`` of :func:`calibrate_shape`; ``info.frames`` index the sequence's frames.
    """
    check_tensor(points, "1 T N 3", "points")
    config = TrackConfig() if config is None else config
    tracked = track(
        model, points, mask, init_pose, init_keypoints=init_keypoints, init=init, config=config,
        camera_centers=camera_centers,
    )  # fmt: skip
    calibration = CalibrationConfig() if calibration is None else calibration
    if calibration.ecm is None:
        calibration = replace(calibration, ecm=config.ecm)
    return calibrate_shape(model, points[0], mask[0], poses=tracked.pose[0], config=calibration, shape=shape)


class _Cylinders(torch.nn.Module):
    """A hand's posed cylinders as a module's forward, for :func:`torch.func.functional_call` on its shape."""

    def __init__(self, hand: HandModel):
        super().__init__()
        self.hand = hand

    def forward(self, pose):
        return self.hand.cylinders(pose)


def _lbfgs(u: torch.Tensor, iters: int) -> torch.optim.LBFGS:
    """L-BFGS on ``u`` for ``iters`` iterations, strong-Wolfe line search, no early stop on small changes."""
    return torch.optim.LBFGS(
        [u], lr=1.0, max_iter=iters, tolerance_grad=0.0, tolerance_change=0.0, line_search_fn="strong_wolfe"
    )


def _occupancy_stage(hand, pts, msk, pose, config, ecm_config, prior_mean, prior_prec, free_idx, lo):
    """The final stage: L-BFGS on the free shape entries and the K poses, minimising the grid cells' binary
    cross-entropy against the cylinders' soft occupancy plus the prior (per cell). Updates ``hand.shape_vector``
    in place; returns the clamped poses, the objective ``[before, after]`` and whether L-BFGS's last step moved
    no shape entry by more than ``config.tol``."""
    dt, dev = hand.shape_vector.dtype, pts.device
    v = config.voxel_size
    if v is None:
        given = ecm_config.voxel_size
        v = float(given) if isinstance(given, int | float) else float(estimate_voxel_size(pts, msk).median())
    cells, occupied, valid = occupancy_cells(pts, msk, v, config.occupancy_band)
    weight = valid.to(dt)
    eps = config.occupancy_outliers
    count = weight.sum()
    wrapper = _Cylinders(hand)
    v0 = hand.shape_vector.detach().clone()
    p0 = pose.detach().clone()
    with torch.no_grad():
        start, end, radius, _ = wrapper(p0)
        near = nearest_cylinders(cells, start, end, radius, config.occupancy_cylinders)
    n = len(free_idx)
    # the shape in millimetres, the palm's position in millimetres, angles in units of OCCUPANCY_ANGLE_UNIT
    scale = torch.full((NUM_PARAMS,), OCCUPANCY_ANGLE_UNIT, dtype=dt, device=dev)
    scale[PALM_T] = 1e-3

    def unpack(u):
        vector = torch.maximum(v0.index_add(0, free_idx, 1e-3 * u[:n]), lo)
        return vector, p0 + scale * u[n:].reshape(p0.shape)

    def objective(vector, p):
        start, end, radius, _ = torch.func.functional_call(wrapper, {"hand.shape_vector": vector}, (p,))
        d = union_sdf(cells, start, end, radius, near)
        bce = (occupancy_cross_entropy(-d / config.occupancy_softness, occupied, eps) * weight).sum()
        e = vector - prior_mean
        return (bce + 0.5 * e @ prior_prec @ e) / count

    u = torch.zeros(n + p0.numel(), dtype=dt, device=dev, requires_grad=True)
    opt = _lbfgs(u, config.occupancy_iters)

    def closure():
        opt.zero_grad()
        f = objective(*unpack(u))
        f.backward()
        return f

    with torch.no_grad():
        before = float(objective(v0, p0))
    with torch.enable_grad():
        opt.step(closure)
    with torch.no_grad():
        vector, p = unpack(u)
        hand.shape_vector.copy_(vector)
        p = hand.clamp(p)
        after = float(objective(vector, p))
        state = opt.state[u]
        last = 1e-3 * float((state["t"] * state["d"][:n]).abs().max()) if "d" in state else math.inf
    return p, [before, after], last <= config.tol
