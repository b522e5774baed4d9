"""Tracking: S sequences x T frames, batched over the sequences, each frame started from the previous one."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
from tqdm.auto import tqdm

from torchhand import so3
from torchhand.errors import ShapeError, check_mask, check_same_device, check_tensor
from torchhand.estimate.em import ECMConfig, check_model_dtype, ecm
from torchhand.estimate.health import FrameHealth, HealthMonitor
from torchhand.estimate.hull import camera_centers_for, fit_hull, predicted_phantoms
from torchhand.estimate.initialization import initialize
from torchhand.estimate.likelihood import estimate_voxel_size
from torchhand.estimate.stages import select_rows
from torchhand.estimate.track_config import TrackConfig, TrackConfigError
from torchhand.hand.model import HandModel
from torchhand.hand.motions import DIGIT_JOINTS
from torchhand.layout import DIGITS, NUM_KEYPOINTS, NUM_PARAMS, PALM_R, PALM_T

__all__ = [
    "TrackResult",
    "track",
    "predict_constant_velocity",
    "digit_hypotheses",
    "RESTART_MARGIN",
    "sequence_offset",
    "sequence_voxel_size",
]


@dataclass
class TrackResult:
    """Per-frame results, each ``(S, T, ...)``: pose ``(S, T, 27)``, keypoints ``(S, T, 21, 3)``, loglik,
    iterations, converged, empty and sparse flags ``(S, T)``, mixing weights ``(S, T, K)``, the health score
    ``(S, T)``, ``reinitialized (S, T)`` bool (the frame was judged lost and re-initialised, its pose the better of
    the tracked fit and the re-initialisation; frame 0 of ``init="auto"`` is not counted), and the fit's
    ``quality (S, T)`` and ``lost (S, T)`` bool (of the pose kept, the re-initialisation's where it was adopted).

    Two signals say whether a frame's fit can be trusted:

    - ``quality`` / ``lost``, the absolute one (:class:`~torchhand.estimate.em.ECMInfo`: how well the frame's
      voxels support the fitted hand, in ``[0, 1]``, higher is better; ``lost``: quality below
      :data:`~torchhand.estimate.likelihood.LOST_QUALITY`): it needs no history, so it judges a sequence's first
      frame too. 0 and not lost for a frame not fitted.
    - ``health``, the sequence-relative one (:mod:`torchhand.estimate.health`: 1 at the sequence's running level,
      below 0 the frame was judged lost; 1 for a frame not judged, and for the first fitted frame, which has no
      level yet).

    ``converged`` only says that the optimiser stopped, not that the fit is where the hand is.

    ``empty``: the frame has no voxels. ``sparse``: it has voxels, but far fewer than the hand's volume predicts
    (``ECMConfig.sparse_fraction``, see :class:`~torchhand.estimate.em.ECMInfo`); an empty frame is not sparse.
    Neither is fitted: such a frame keeps the previous frame's pose and is not ``converged``.
    """

    pose: torch.Tensor
    keypoints: torch.Tensor
    loglik: torch.Tensor
    iterations: torch.Tensor
    converged: torch.Tensor
    empty: torch.Tensor
    sparse: torch.Tensor
    weights: torch.Tensor
    health: torch.Tensor
    reinitialized: torch.Tensor
    quality: torch.Tensor
    lost: torch.Tensor

    def sequence(self, s: int) -> TrackResult:
        """The result of sequence ``s`` alone (leading dim kept as 1)."""
        return TrackResult(*(getattr(self, f)[s : s + 1] for f in self.__dataclass_fields__))


def predict_constant_velocity(model: HandModel, prev: torch.Tensor, prev2: torch.Tensor) -> torch.Tensor:
    """Constant-velocity prediction ``(B, 27)`` from the two previous poses; rotation on the manifold."""
    pred = 2 * prev - prev2
    R1, R2 = so3.exp(prev[:, PALM_R]), so3.exp(prev2[:, PALM_R])
    pred[:, PALM_R] = so3.log(R1 @ R2.transpose(-1, -2) @ R1)
    return model.clamp(pred)


#: nats per voxel by which a digit restart must beat the fit from the start to be chosen (``digit_restarts``)
RESTART_MARGIN = 1e-4


def digit_hypotheses(model: HandModel, start: torch.Tensor) -> torch.Tensor:
    """The starts of a frame with digit restarts: ``start (S, 27)`` itself, then ``start`` with one digit's joints
    (thumb, index, middle, ring, little) reset to the rest pose: ``(S, 6, 27)``."""
    rest = model.rest_pose(1).to(start)
    hyps = [start]
    for d in DIGITS:
        h = start.clone()
        h[:, DIGIT_JOINTS[d]] = rest[:, DIGIT_JOINTS[d]]
        hyps.append(h)
    return torch.stack(hyps, 1)


def _config_rows(config: ECMConfig, rows: torch.Tensor) -> ECMConfig:
    """``config`` for the batch rows ``rows`` of the sequences: a per-sequence ``voxel_size (S,)`` indexed."""
    vs = config.voxel_size
    if isinstance(vs, torch.Tensor) and vs.dim() == 1:
        return dataclasses.replace(config, voxel_size=vs[rows])
    return config


def _fit_restarts(model, pts, mask, start, log_weights, config, phantom):
    """ECM from :func:`digit_hypotheses` of ``start`` on ``mask & ~phantom`` (``phantom`` None: all voxels); per
    sequence the fit of the highest log-likelihood (all on the same voxels). Returns pose, log weights, info and
    the index ``(S,)`` of the chosen hypothesis (0: the start)."""
    hyps = digit_hypotheses(model, start)  # (S, H, 27)
    S, H = hyps.shape[:2]
    fit_mask = mask if phantom is None else mask & ~phantom
    rows = torch.arange(S, device=pts.device).repeat_interleave(H)  # each sequence's row, H times
    lw = None if log_weights is None else log_weights[rows]
    pose, lw, info = ecm(model, pts[rows], fit_mask[rows], hyps.reshape(S * H, -1), lw, _config_rows(config, rows))
    score = torch.where(info.empty | info.sparse, torch.zeros_like(info.loglik), info.loglik).reshape(S, H)
    best = score.argmax(1)
    # a restart must beat the start's own fit by a margin: a digit already near rest converges to the start's fit
    # up to rounding, and a restart chosen on that would only drop the next frame's velocity
    gain = score.gather(1, best[:, None])[:, 0] - score[:, 0]
    best = torch.where(gain > RESTART_MARGIN * fit_mask.sum(-1).clamp(min=1), best, torch.zeros_like(best))
    pick = torch.arange(S, device=best.device) * H + best
    fields = {f.name: select_rows(getattr(info, f.name), pick) for f in dataclasses.fields(info)}
    fields["iterations"] = info.iterations.reshape(S, H).sum(1)
    return pose[pick], lw[pick], type(info)(**fields), best


def _first_frames(points: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Each sequence's first frame with voxels: its points ``(S, N, 3)`` and mask ``(S, N)`` (frame 0 if none)."""
    mask = mask.bool()
    first = mask.any(-1).int().argmax(-1)  # (S,)
    rows = torch.arange(points.shape[0], device=points.device)
    return points[rows, first], mask[rows, first]


def sequence_offset(points: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """The shift ``(S, 3)`` that :func:`track` subtracts from each sequence of ``points (S, T, N, 3)``,
    ``mask (S, T, N)`` (and adds back to its results): the centroid of its first frame with voxels, rounded to
    whole metres.

    Rounded, the shift is exact in floating point (a coordinate within a factor of 2 of it loses nothing), so
    the tracker sees the same voxels as if they had been recorded near the origin; data within half a metre of
    the origin are not shifted at all. Float32 coordinates near 100 m are themselves rounded to 7.6 um: that
    rounding stays in the data.
    """
    S, T, N, _ = points.shape
    if T == 0 or N == 0:
        return points.new_zeros(S, 3)
    pts, m = _first_frames(points, mask)
    n = m.sum(1).clamp(min=1)[:, None]
    return ((pts * m[..., None]).sum(1) / n).round()


def sequence_voxel_size(points: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Each sequence's voxel size ``(S,)`` from ``points (S, T, N, 3)``, ``mask (S, T, N)``: the
    :func:`~torchhand.estimate.likelihood.estimate_voxel_size` of its first frame with voxels (0.003 for a sequence
    without any)."""
    S, T, N, _ = points.shape
    if T == 0 or N == 0:
        return points.new_full((S,), 0.003)
    return estimate_voxel_size(*_first_frames(points, mask))


def track(
    model: HandModel,
    points: torch.Tensor,
    mask: torch.Tensor,
    init_pose: torch.Tensor | None = None,
    *,
    init_keypoints: torch.Tensor | None = None,
    init: str | None = None,
    config: TrackConfig | None = None,
    camera_centers: torch.Tensor | None = None,
    progress: bool = False,
) -> TrackResult:
    """Track S sequences of T voxel frames together.

    Args:
        points: ``(S, T, N, 3)`` voxel centres, padded, in the model's dtype (a :class:`DTypeError` otherwise);
            mask: ``(S, T, N)`` bool. Sequences of different lengths are padded with empty frames (mask all
            False), which keep the previous pose and are flagged; ``N = 0`` makes every frame empty.
        init_pose: ``(S, 27)`` pose of frame 0's start; or init_keypoints: ``(S, 21, 3)``, fitted by
            :meth:`HandModel.fit_keypoints`. Either is cast to the model's dtype.
        init: ``"auto"`` instead of either: each sequence's first frame with voxels is fitted without a start by
            :func:`~torchhand.estimate.initialization.initialize` (with :meth:`TrackConfig.init_config`), and
            tracking goes on from there.
        config: how to track (:class:`~torchhand.estimate.track_config.TrackConfig`; default ``TrackConfig()``):
            the ECM settings, the start of each frame (``velocity``), recovery, digit restarts, the hull-aware fit.
            Not changed: the tracker works on copies.
        camera_centers: ``(C, 3)`` or ``(S, C, 3)``, the centres of the cameras that carved the voxels; needed by,
            and only allowed with, ``config.hull_aware``.
        progress: show a progress bar over frames.

    Each frame is fitted once from its start (the previous pose, or with ``config.velocity`` a constant-velocity
    prediction of the two previous poses), in one of three ways:

    - plain: :func:`~torchhand.estimate.em.ecm`;
    - hull-aware (``config.hull_aware``): :func:`~torchhand.estimate.hull.fit_hull` with ``config.hull``, the
      voxels that the start pose's own visual hull holds outside its solid (the phantom volume between curled
      fingers) left out. For filled solids it changes little. The health score and a re-initialisation then see
      the voxels the fit explained (without the phantoms), so that both candidates of a lost frame are scored on
      the same voxels;
    - digit restarts (``config.digit_restarts``): ECM from six starts, the start and the start with one digit
      reset to the rest pose (:func:`digit_hypotheses`), batched; the fit of the highest log-likelihood is kept
      if it beats the start's fit by ``RESTART_MARGIN`` nats per voxel: a digit caught in a wrong basin (a thumb
      left folded in a hull's bulk over the palm after it straightened) is restarted. Hull-aware, the phantoms
      are those of the start for all six (``hull.passes`` is not used), so that the fits are scored on the same
      voxels. After a restart is chosen, the next frame starts without a velocity.

    With ``config.recover`` a frame judged lost (its fit ``lost``, quality below
    :data:`~torchhand.estimate.likelihood.LOST_QUALITY`, or its health score below 0,
    :mod:`torchhand.estimate.health` with ``config.health``) is re-initialised:
    :func:`~torchhand.estimate.initialization.initialize` with the start as one of its hypotheses. Of the tracked
    fit and the re-initialisation the one not lost is kept, or when both are (or neither is) the better scoring;
    the next frame starts from it without a velocity (the health score is computed anyway; the check reads one
    flag per frame from the device). A frame judged lost does not move the health monitor's running level.

    Returns:
        A :class:`TrackResult`. Every pose lies within the joint limits. Unless ``config.ecm.voxel_size`` is given,
        each sequence's voxel size is estimated once (:func:`sequence_voxel_size`); it sets the occupied outlier
        density and the ``sparse`` flag. Nothing depends on where the data lie: each sequence is tracked shifted
        by :func:`sequence_offset` (exact), every frame fitted centred on its voxels (see
        :func:`~torchhand.estimate.em.ecm`).

    Raises:
        ShapeError, DTypeError, DeviceError: malformed inputs. ValueError: not exactly one of ``init_pose``,
        ``init_keypoints`` and ``init="auto"``. TrackConfigError: ``config`` not a TrackConfig, or camera centres
        without ``hull_aware`` (or the reverse).
    """
    config = TrackConfig() if config is None else config
    if not isinstance(config, TrackConfig):
        raise TrackConfigError(f"track: config: expected a TrackConfig, got {type(config).__name__}")
    check_tensor(points, "S T N 3", "points")
    check_mask(mask, points)
    check_same_device(points, mask, model.lower, names=("points", "mask", "model"))
    check_model_dtype(model, points=points)
    S, T = points.shape[:2]
    if T == 0:
        raise ShapeError(f"points: expected at least one frame, got shape {tuple(points.shape)}")
    if init not in (None, "auto"):
        raise ValueError(f"track: init: expected None or 'auto', got {init!r}")
    given = (init_pose is not None) + (init_keypoints is not None) + (init is not None)
    if given != 1:
        raise ValueError("track: give exactly one of init_pose (S, 27), init_keypoints (S, 21, 3) or init='auto'")
    if config.hull_aware != (camera_centers is not None):
        raise TrackConfigError(
            "track: hull_aware needs camera_centers (C, 3) or (S, C, 3)"
            if config.hull_aware
            else "track: camera_centers are only used hull-aware (TrackConfig(hull_aware=True))"
        )
    if init_pose is not None:
        check_tensor(init_pose, f"S {NUM_PARAMS}", "init_pose")
        if init_pose.shape[0] != S:
            raise ShapeError(f"init_pose: expected {S} poses (one per sequence), got {init_pose.shape[0]}")
        check_same_device(init_pose, model.lower, names=("init_pose", "model"))
    elif init_keypoints is not None:
        check_tensor(init_keypoints, f"S {NUM_KEYPOINTS} 3", "init_keypoints")
        if init_keypoints.shape[0] != S:
            raise ShapeError(f"init_keypoints: expected {S} sets, got {init_keypoints.shape[0]}")
        check_same_device(init_keypoints, model.lower, names=("init_keypoints", "model"))
    # track near the origin: every frame shifted by its sequence's offset (frame by frame, no copy of the whole
    # sequence), added back to the results at the end
    offset = sequence_offset(points, mask)  # (S, 3)
    voxel_size = None  # the voxel spacing is a property of the sequence: estimated once, from its first voxels
    if config.ecm.voxel_size is None or (config.init.ecm is not None and config.init.ecm.voxel_size is None):
        voxel_size = sequence_voxel_size(points, mask)
    ecm_config = _with_voxel_size(config.ecm, voxel_size)
    init_config = config.init_config(ecm_config)
    init_config = dataclasses.replace(init_config, ecm=_with_voxel_size(init_config.ecm, voxel_size))
    if camera_centers is not None:
        camera_centers = camera_centers_for(camera_centers, S, model) - offset[:, None]
    if init_pose is not None:
        pose = model.clamp(init_pose.to(model.dtype))
        pose[:, PALM_T] = pose[:, PALM_T] - offset
    elif init_keypoints is not None:
        pose = model.fit_keypoints(init_keypoints.to(model.dtype) - offset[:, None])
    else:
        first_pts, first_mask = _first_frames(points, mask)
        pose, _, _ = initialize(model, first_pts - offset[:, None], first_mask, init_config)
    monitor = HealthMonitor(model, S, config.health)
    log_weights = None
    prev2 = None
    keys = ("pose", "loglik", "iterations", "converged", "empty", "sparse", "weights", "health", "reinitialized",
            "quality", "lost")  # fmt: skip
    out = {k: [] for k in keys}
    for t in tqdm(range(T), desc="tracking", unit="frame", disable=not progress, leave=False):
        start = pose
        if config.velocity and prev2 is not None:
            start = predict_constant_velocity(model, pose, prev2)
        pts_t, mask_t = points[:, t] - offset[:, None], mask[:, t]
        new_pose, new_lw, info, fit_mask, restarted = _fit_frame(
            model, pts_t, mask_t, start, log_weights, config, ecm_config, camera_centers
        )
        # a frame not fitted (empty or sparse) keeps the previous pose (not the prediction) and its weights
        skip = info.empty | info.sparse
        n_valid = mask_t.sum(-1)
        h = monitor.check(pts_t, fit_mask, new_pose, ~skip)
        reinit = torch.zeros_like(skip)
        if config.recover and bool((h.lost | info.lost).any()):
            new_pose, new_lw, info, h, reinit = _recover(
                model, pts_t, fit_mask, start, new_pose, new_lw, info, h, monitor, n_valid, ~skip, init_config
            )
        monitor.update(h, ~skip & ~h.lost & ~info.lost)
        new_pose = torch.where(skip[:, None], pose, new_pose)
        if log_weights is not None:
            new_lw = torch.where(skip[:, None], log_weights, new_lw)
        prev2, pose, log_weights = pose, new_pose, new_lw
        if config.recover and bool(reinit.any()):
            prev2 = torch.where(reinit[:, None], pose, prev2)  # no velocity across a re-initialisation
        if restarted is not None:
            prev2 = torch.where((restarted & ~skip)[:, None], pose, prev2)  # nor across a digit restart
        out["pose"].append(pose)
        out["loglik"].append(info.loglik)
        out["iterations"].append(info.iterations)
        out["converged"].append(info.converged)
        out["empty"].append(info.empty)
        out["sparse"].append(info.sparse)
        out["weights"].append(info.weights)
        out["health"].append(h.score)
        out["reinitialized"].append(reinit)
        out["quality"].append(info.quality)
        out["lost"].append(info.lost)
    stacked = {k: torch.stack(v, 1) for k, v in out.items()}
    kp = model.keypoints(stacked["pose"]) + offset[:, None, None]
    stacked["pose"][..., PALM_T] += offset[:, None]
    return TrackResult(keypoints=kp, **stacked)


def _with_voxel_size(config: ECMConfig, voxel_size: torch.Tensor | None) -> ECMConfig:
    """``config`` with the sequences' ``voxel_size (S,)`` where it has none (a copy; the caller's is kept)."""
    if config.voxel_size is None and voxel_size is not None:
        return dataclasses.replace(config, voxel_size=voxel_size)
    return config


def _fit_frame(model, pts, mask, start, log_weights, config: TrackConfig, ecm_config: ECMConfig, camera_centers):
    """One time step's fit of ``pts (S, N, 3)``, ``mask (S, N)`` from ``start (S, 27)``, as ``config`` says (plain
    ECM, hull-aware, or with digit restarts; see :func:`track`). Returns the pose ``(S, 27)``, log weights
    ``(S, K)``, ECM info, the voxels the fit explained ``(S, N)`` (without the phantoms when hull-aware) and, with
    digit restarts, the flags ``(S,)`` of the frames restarted (else None)."""
    phantom = None
    restarted = None
    if config.digit_restarts:
        if config.hull_aware:
            phantom = predicted_phantoms(model, start, pts, mask, camera_centers, ecm_config, config.hull)
        pose, lw, info, chosen = _fit_restarts(model, pts, mask, start, log_weights, ecm_config, phantom)
        restarted = chosen > 0
    elif config.hull_aware:
        pose, lw, info, phantom = fit_hull(
            model, pts, mask, start, camera_centers, log_weights, ecm_config, config.hull
        )
    else:
        pose, lw, info = ecm(model, pts, mask, start, log_weights, ecm_config)
    fit_mask = mask if phantom is None else mask & ~phantom
    return pose, lw, info, fit_mask, restarted


def _recover(model, pts, mask, start, pose, log_weights, info, h: FrameHealth, monitor, n_valid, fitted, init_config):
    """Re-initialise the lost frames of one time step (health score below 0 or fit ``lost``, see :func:`track`);
    returns the pose, log weights, ECM info (quality and lost flag included) and health with the adopted
    re-initialisations, and the flags ``(S,)`` of the frames re-initialised."""
    lost = (h.lost | info.lost) & fitted
    idx = lost.nonzero().squeeze(1)
    reinit = lost.clone()
    if idx.numel() == 0:
        return pose, log_weights, info, h, reinit
    init_config = dataclasses.replace(init_config, ecm=_config_rows(init_config.ecm, idx))
    r_pose, r_score, r_info = initialize(model, pts[idx], mask[idx], init_config, extra=start[idx, None])
    # the fit not lost wins; between two lost (or two kept) fits, the better score
    r_lost, t_lost = r_info.ecm.lost, info.lost[idx]
    better = torch.zeros_like(lost)
    better[idx] = torch.where(r_lost == t_lost, r_score > info.loglik[idx], t_lost)
    sel = better[:, None]
    pose = pose.clone()
    pose[idx] = torch.where(sel[idx], r_pose, pose[idx])
    r_lw = torch.log(r_info.ecm.weights.clamp(min=1e-30)).to(log_weights.dtype)
    log_weights = log_weights.clone()
    log_weights[idx] = torch.where(sel[idx], r_lw, log_weights[idx])
    fields = {}
    for f in dataclasses.fields(info):
        v, rv = getattr(info, f.name), getattr(r_info.ecm, f.name)
        if v is None or rv is None:  # a field one of the fits has not (the forearm term's parameters)
            fields[f.name] = None
            continue
        v = v.clone()
        if f.name == "iterations":
            rv = rv + v[idx]  # both fits' iterations
        v[idx] = torch.where(better[idx].reshape(-1, *([1] * (v.dim() - 1))), rv.to(v.dtype), v[idx])
        fields[f.name] = v
    info = type(info)(**fields)
    h = monitor.check(pts, mask, pose, fitted)
    return pose, log_weights, info, h, reinit
