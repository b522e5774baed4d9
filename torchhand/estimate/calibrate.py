"""Hand-shape calibration: the hand's dimensions estimated from voxel frames jointly with their poses.

``CalibrationConfig.data_term`` says what the shape is fitted to.

**Occupancy** (``"occupancy"``, the default): L-BFGS (strong-Wolfe line search, ``occupancy_iters`` iterations) on
the shape entries being estimated (``CalibrationConfig.free``) and the K poses at once, from the given poses,
minimising the binary cross-entropy of the voxel grid's cells against the hand's soft occupancy plus the
anthropometric prior ``0.5 w (s - s0)^T L (s - s0)`` (per cell). Every cell of the grid the voxels lie on within
``occupancy_band`` cells of an occupied one is labelled occupied or empty (:func:`occupancy_cells`); the model's
union of solid cylinders (differentiable in the shape vector through a learnable-shape
:class:`~torchhand.hand.model.HandModel`) predicts a cell occupied with probability
``sigmoid(-d / occupancy_softness)``, ``d`` the cell centre's signed distance to the union (:func:`cylinder_sdf`,
the minimum over the cell's ``occupancy_cylinders`` nearest cylinders). For filled solids the true sizes label
every cell correctly, and the objective peaks within a few tenths of a millimetre of them (measured: 0.1-0.4 mm,
slightly small, one entry varied at a time at the true poses). Voxels are taken as centres of one regular
axis-aligned grid (filled solids, carved hulls); a visual hull's phantom volume counts as occupied, as it does
for the mixture.

**Mixture** (``"mixture"``): up to ``rounds`` alternations of two steps.

1. *Poses*: :func:`torchhand.estimate.em.ecm` on the K frames with the current hand, each frame from its
   previous pose.
2. *Shape and poses together*: with the mixing weights of that ECM fixed, L-BFGS (``shape_iters`` iterations)
   on the free shape entries and the K poses, minimising the observed-data negative log-likelihood of the mixture
   (the 16 segment Gaussians plus the box outlier component, :func:`~torchhand.estimate.mixture.e_step_kn`) over
   the K frames plus the prior. The segments' means and covariances are the moments of their uniformly filled
   cylinders (plus the ECM's extra variance). (A shape-only Newton step on EM's Q function converged far more
   slowly: a length moves the boundary between neighbouring segments, which EM follows only slowly.)

The mixture of Gaussians is not the filled cylinders: its likelihood is highest a millimetre or more away from the
true lengths, and it trades neighbouring phalanges' lengths off (one longer, the next shorter). On the
``calibrate`` bench suite (3 hands, true poses given) it ended 3.8-5.3 mm off in the worst length and tracking
with its shape was 2.0-2.5x worse than with the true one; the occupancy ends 0.42-0.45 mm off (radii 0.27-0.31
mm) and tracks slightly better than the true hand (0.85-0.87x: the tracker's mixture has its own bias). From
the poses tracked with the default hand, 8 more hands: 0.41-0.56 mm, radii 0.25-0.39 mm, 0.87-0.92x. ``"both"``
runs the mixture rounds, then the occupancy from their result: the mixture's trade-offs are a poor start (with
100 iterations one of 3 hands ended 3.8 mm off). On a visual hull both data terms fit the hull's bulk: on the
8-camera hull of the realistic hand (:mod:`torchhand.observe.realistic`, the wave) tracking with the calibrated
hand was 5.8 mm (occupancy) and 5.5 mm (mixture) mean off against 2.95 mm with the default hand (radii 2.4-2.8
mm thicker, the palm 8 mm); on its filled voxels 3.9 and 4.0 mm against 6.6 mm.

In both, the shape is parametrised in millimetres, the poses in millimetres and 10 mrad (the mixture) or 30 mrad
(the occupancy, :data:`OCCUPANCY_ANGLE_UNIT`), so that L-BFGS sees like scales; sizes stay at least ``min_size``.
After the fit, one pose ECM with the calibrated hand gives the frames' final poses (:class:`CalibrationInfo`).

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
from torchhand.estimate.em import ECMConfig, ECMInfo, check_model_dtype, ecm, estimate_voxel_size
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
    "occupancy_cells",
    "cylinder_sdf",
    "occupancy_cross_entropy",
    "CalibrationError",
    "DATA_TERMS",
]

#: the shape entries that are sizes (lengths and radii, and the palm radius): kept at least ``min_size`` metres
_SIZES = [*range(30), 51]
#: the occupancy stage's angle unit (radians per L-BFGS unit; shape and palm position in millimetres). It sets
#: L-BFGS's first steps: on a hand whose middle phalanx the poses tracked with the default hand left 4.8 mm too
#: long (and the distal one 5.0 mm too short), 100 iterations ended 0.42 mm off with 30 mrad, 4.8-5.0 mm off with
#: 10 mrad (the mixture step's unit) and 3 mrad, 0.64 mm off with 100 mrad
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
        ecm: the pose steps' settings (default ``ECMConfig()``).
        occupancy_iters: L-BFGS iterations of the occupancy stage on the shape and the K poses. From poses tracked
            with the default hand, two of eight scaled hands started with a phalanx trade-off (one phalanx's length
            4-8 mm too long, the next one's as much too short, the joint angles compensating): 100 iterations left
            them 4.1 and 8.1 mm off, 300 0.42 and 0.52 mm (from the true poses 100 were enough).
        occupancy_softness: the occupancy's logistic scale (metres): a cell at signed distance ``d`` from the
            cylinders is predicted occupied with probability ``sigmoid(-d / occupancy_softness)``.
        occupancy_band: empty cells within this many cells (Chebyshev distance) of an occupied one are used.
        occupancy_cylinders: each cell's distance is to its this many nearest cylinders (chosen once, at the
            start of the stage; the union's distance is their minimum). A band of 1 with 3 cylinders (the
            defaults) took half the time per iteration of 2 with 4 and ended as close (0.51 against 0.52 mm worst
            length after 300 iterations on a hand started from tracked poses).
        occupancy_outliers: the fraction ``eps`` of cells whose label may be wrong (clutter voxels, holes): the
            predicted occupancy is ``eps + (1 - 2 eps) sigmoid(-d / softness)`` (:func:`occupancy_cross_entropy`).
        voxel_size: the grid's spacing for the occupancy stage (metres); ``None``: ``ecm.voxel_size`` when it is a
            number, else estimated from the voxels (:func:`~torchhand.estimate.em.estimate_voxel_size`, the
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
    ecm: ECMConfig = field(default_factory=ECMConfig)
    occupancy_iters: int = 300
    occupancy_softness: float = 1e-3
    occupancy_band: int = 1
    occupancy_cylinders: int = 3
    occupancy_outliers: float = 1e-3
    voxel_size: float | None = None

    def __post_init__(self):
        if self.frames is not None and (int(self.frames) != self.frames or self.frames < 1):
            raise ValueError(f"CalibrationConfig.frames: expected an int >= 1 or None, got {self.frames!r}")
        for name in ("rounds", "shape_iters", "prior_samples", "occupancy_iters", "occupancy_band",
                     "occupancy_cylinders"):  # fmt: skip
            v = getattr(self, name)
            if int(v) != v or v < 1:
                raise ValueError(f"CalibrationConfig.{name}: expected an int >= 1, got {v!r}")
        for name in ("tol", "prior_weight", "min_size"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"CalibrationConfig.{name}: expected a finite number >= 0, got {v!r}")
        if self.free not in ("sizes", "all"):
            raise ValueError(f"CalibrationConfig.free: expected 'sizes' or 'all', got {self.free!r}")
        for name in ("prior_floor", "angle_floor", "occupancy_softness"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"CalibrationConfig.{name}: expected a positive number, got {v!r}")
        if not (0 <= self.occupancy_outliers < 0.5):
            raise ValueError(
                f"CalibrationConfig.occupancy_outliers: expected a number in [0, 0.5), got {self.occupancy_outliers!r}"
            )
        if self.data_term not in DATA_TERMS:
            raise ValueError(f"CalibrationConfig.data_term: expected one of {DATA_TERMS}, got {self.data_term!r}")
        if self.voxel_size is not None and not (math.isfinite(self.voxel_size) and self.voxel_size > 0):
            raise ValueError(
                f"CalibrationConfig.voxel_size: expected a positive number or None, got {self.voxel_size!r}"
            )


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


def occupancy_cells(
    points: torch.Tensor, mask: torch.Tensor, voxel_size: float, band: int = 2
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The grid cells around voxels, each labelled occupied or empty.

    The voxels ``points (T, N, 3)`` (``mask (T, N)``) are taken as centres of one regular axis-aligned grid of
    spacing ``voxel_size`` (its offset from the origin: the circular mean of the voxels' offsets, so any grid
    phase works); a cell is occupied when a voxel rounds to it. The empty cells are those within ``band`` cells
    (Chebyshev distance) of an occupied one.

    Returns:
        ``(cells, occupied, valid)``: ``(T, Q, 3)`` cell centres (the points' dtype and device; each frame's
        occupied cells first, then its empty ones, padded with zeros), ``(T, Q)`` bool occupied, ``(T, Q)`` bool
        real cells (not padding).
    """
    check_tensor(points, "T N 3", "points")
    check_mask(mask, points, "mask")
    if not (math.isfinite(voxel_size) and voxel_size > 0):
        raise ValueError(f"occupancy_cells: voxel_size must be a positive number, got {voxel_size!r}")
    if int(band) != band or band < 1:
        raise ValueError(f"occupancy_cells: band must be an int >= 1, got {band!r}")
    T, dev = points.shape[0], points.device
    mask = mask.bool()
    r = points.double() / voxel_size
    frame = torch.nonzero(mask)[:, 0]
    if frame.numel() == 0:
        raise CalibrationError("occupancy_cells: no voxels")
    angle = 2 * math.pi * r[mask]
    phase = torch.atan2(angle.sin().mean(0), angle.cos().mean(0)) / (2 * math.pi)  # (3,) in cells
    idx = (r[mask] - phase).round().long()
    lo = idx.amin(0) - band
    idx = idx - lo
    M = int(idx.max()) + band + 1
    radix = torch.tensor([M * M * M, M * M, M, 1], device=dev)

    def encode(b, ijk):
        return b * radix[0] + (ijk * radix[1:]).sum(-1)

    occupied = torch.unique(encode(frame, idx))
    step = torch.arange(-1, 2, device=dev)
    offsets = torch.stack(torch.meshgrid(step, step, step, indexing="ij"), -1).reshape(-1, 3)
    offsets = (offsets * radix[1:]).sum(-1)  # the 27 neighbours' key offsets (a frame never wraps: margins)
    around = occupied
    for _ in range(int(band)):
        around = torch.unique((around[:, None] + offsets[None]).flatten())
    empty = around[~torch.isin(around, occupied)]
    keys = torch.cat([occupied, empty])
    label = torch.cat([torch.ones_like(occupied, dtype=torch.bool), torch.zeros_like(empty, dtype=torch.bool)])
    b = keys // radix[0]
    order = torch.sort(b * 2 + (~label).long(), stable=True).indices  # by frame, occupied first
    keys, label, b = keys[order], label[order], b[order]
    ijk = torch.stack([(keys // radix[1]) % M, (keys // radix[2]) % M, keys % M], -1) + lo
    counts = torch.bincount(b, minlength=T)
    first = torch.cumsum(counts, 0) - counts
    slot = torch.arange(len(keys), device=dev) - first[b]
    Q = int(counts.max())
    cells = points.new_zeros(T, Q, 3)
    cells[b, slot] = ((ijk.double() + phase) * voxel_size).to(points.dtype)
    occ = torch.zeros(T, Q, dtype=torch.bool, device=dev)
    occ[b, slot] = label
    valid = torch.zeros(T, Q, dtype=torch.bool, device=dev)
    valid[b, slot] = True
    return cells, occ, valid


def cylinder_sdf(x: torch.Tensor, start: torch.Tensor, end: torch.Tensor, radius: torch.Tensor) -> torch.Tensor:
    """Signed distances of points to flat-capped solid cylinders (negative inside).

    Args:
        x: ``(..., 3)`` points. start, end: ``(..., 3)`` the cylinders' cap centres; radius: ``(...)``; all
            broadcast together.

    Returns:
        ``(...)`` the signed distance to each cylinder's surface (the exact Euclidean one: inside, minus the
        distance to the nearest of side and caps; outside, the distance to the solid). Differentiable in all
        inputs (a point on the axis or on a rim edge gets a finite gradient).
    """
    axis = end - start
    length = axis.norm(dim=-1).clamp(min=1e-12)
    rel = x - start
    t = (rel * axis).sum(-1) / length
    rad = ((rel * rel).sum(-1) - t * t).clamp(min=1e-18).sqrt()
    dr = rad - radius
    dz = (t - length / 2).abs() - length / 2
    outside = (dr.clamp(min=0).square() + dz.clamp(min=0).square()).clamp(min=1e-18).sqrt()
    return torch.maximum(dr, dz).clamp(max=0) + torch.where((dr > 0) | (dz > 0), outside, torch.zeros_like(outside))


def occupancy_cross_entropy(logits: torch.Tensor, occupied: torch.Tensor, eps: float = 0.0) -> torch.Tensor:
    """Per-cell binary cross-entropy of occupancy labels under a robust soft occupancy.

    A cell of logit ``z`` is predicted occupied with probability ``p = eps + (1 - 2 eps) sigmoid(z)``: a fraction
    ``eps`` of labels may be wrong either way (clutter voxels, holes), so that no cell costs more than
    ``-log(eps)`` (without that floor a clutter voxel centimetres away pulls the cylinders linearly in its distance).

    Args:
        logits: ``(...)`` (e.g. ``-d / softness``, ``d`` the signed distance). occupied: ``(...)`` bool labels.
        eps: the label-noise floor, in ``[0, 0.5)``; 0 is the plain logistic cross-entropy.

    Returns:
        ``(...)`` ``-log p`` for occupied cells, ``-log(1 - p)`` for empty ones; differentiable in ``logits``.
    """
    if not (0 <= eps < 0.5):
        raise ValueError(f"occupancy_cross_entropy: eps must be in [0, 0.5), got {eps!r}")
    z = torch.where(occupied, logits, -logits)
    log_p = torch.nn.functional.logsigmoid(z)
    if eps > 0:
        log_p = torch.logaddexp(log_p + math.log1p(-2 * eps), torch.full_like(log_p, math.log(eps)))
    return -log_p


def _nearest_cylinders(cells, start, end, radius, k: int) -> torch.Tensor:
    """``(T, Q, k)`` indices of each cell's ``k`` nearest cylinders (by signed distance), one frame at a time."""
    out = []
    for b in range(cells.shape[0]):
        d = cylinder_sdf(cells[b][:, None], start[b][None], end[b][None], radius)  # (Q, P)
        out.append(d.topk(min(k, d.shape[-1]), dim=-1, largest=False).indices)
    return torch.stack(out)


def _union_sdf(cells, start, end, radius, near) -> torch.Tensor:
    """``(T, Q)`` signed distance of the cells to the union of their ``near (T, Q, k)`` cylinders."""
    b = torch.arange(cells.shape[0], device=cells.device)[:, None, None]
    d = cylinder_sdf(cells[:, :, None], start[b, near], end[b, near], radius[near])
    return d.amin(-1)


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
            hand, pts, msk, pose, config, prior_mean, prior_prec, free_idx, lo
        )
    with torch.no_grad():
        pose, log_w, info = ecm(hand, pts, msk, pose, log_weights=log_w, config=ecm_config)
    vector = hand.shape_vector.detach().clone()
    out = HandShape.from_vector(vector, name="calibrated")
    return out, CalibrationInfo(frames, pose, vector, rounds, converged, history, info, occupancy)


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


def _occupancy_stage(hand, pts, msk, pose, config, prior_mean, prior_prec, free_idx, lo):
    """The final stage: L-BFGS on the free shape entries and the K poses, minimising the grid cells' binary
    cross-entropy against the cylinders' soft occupancy plus the prior (per cell). Updates ``hand.shape_vector``
    in place; returns the clamped poses, the objective ``[before, after]`` and whether L-BFGS's last step moved
    no shape entry by more than ``config.tol``."""
    dt, dev = hand.shape_vector.dtype, pts.device
    v = config.voxel_size
    if v is None:
        given = config.ecm.voxel_size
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
        near = _nearest_cylinders(cells, start, end, radius, config.occupancy_cylinders)
    n = len(free_idx)
    # the shape in millimetres, the palm's position in millimetres, angles in units of OCCUPANCY_ANGLE_UNIT
    scale = torch.full((NUM_PARAMS,), OCCUPANCY_ANGLE_UNIT, dtype=dt, device=dev)
    scale[PALM_T] = 1e-3

    def unpack(u):
        vector = torch.maximum(v0.index_add(0, free_idx, 1e-3 * u[:n]), lo)
        return vector, p0 + scale * u[n:].reshape(p0.shape)

    def objective(vector, p):
        start, end, radius, _ = torch.func.functional_call(wrapper, {"hand.shape_vector": vector}, (p,))
        d = _union_sdf(cells, start, end, radius, near)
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
