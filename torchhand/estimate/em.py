"""The ECM loop: E-step, mixing-weight update, constrained M-step, per-element convergence.

A fit runs in stages (the coarse-to-fine extra variances, then the final one), each to convergence; the state
the loops carry between iterations is :mod:`torchhand.estimate.stages`'s.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import torch

from torchhand.errors import DTypeError, ShapeError, check_mask, check_same_device, check_tensor
from torchhand.estimate.likelihood import (
    LOST_QUALITY,
    OUTLIER_DENSITIES,
    background_log_density,
    estimate_voxel_size,
    expected_voxels,
    forearm_start,
    forearm_update,
    initial_log_weights,
    joint_prior_logpdf,
    mixing_weight_floor,
    pose_quality,
    segment_precisions,
)
from torchhand.estimate.mixture import (
    Statistics,
    e_step_kn,
    outlier_log_density,
    sufficient_statistics_kn,
    update_log_weights,
    voxel_features,
)
from torchhand.estimate.mstep import ExactObjective, paper_m_step, prior_weights
from torchhand.estimate.stages import ExactState, Frames, StageResult
from torchhand.hand.model import HandModel
from torchhand.hand.state import HandState, Jacobians, retract_pose
from torchhand.layout import NUM_COMPONENTS, NUM_PARAMS, NUM_SEGMENTS, PALM_T
from torchhand.solver import ECM_DAMPING, DampingPolicy, lm_start, lm_step, lm_update

__all__ = [
    "ECMConfig",
    "ECMInfo",
    "ecm",
    "ecm_step",
    "weight_floor",
    "check_model_dtype",
    "WIDE_BASIN",
]

#: coarse-to-fine extra variances for a single fit from a rough start: (10 mm)^2 then (5 mm)^2
WIDE_BASIN = (1e-4, 2.5e-5)


@dataclass
class ECMConfig:
    """Settings of :func:`ecm`.

    Attributes:
        method: ``"exact"`` or ``"paper"`` M-step.
        max_iters: EM iteration cap per frame.
        tol: convergence when the log-likelihood changes by less than ``tol`` per voxel ...
        step_tol: ... and no pose parameter moved by more than ``step_tol`` (metres / radians).
        stop: the exact loop's convergence test: ``"gain"`` (both of the above) or ``"step"`` (the pose step
            alone, ``tol`` unused: EM's small likelihood gains far from the optimum under fast motion no longer
            stop it; :meth:`low_lag` pairs it with a tighter ``step_tol`` and more iterations). The paper loop
            always uses both.
        m_iters: Gauss-Newton iterations inside one paper M-step (the exact M-step takes one damped step per
            EM iteration, accepted on the observed-data log-posterior).
        outliers: add the uniform outlier component.
        outlier_weight: its starting mixing weight.
        weight_floor: a segment's weight never falls below this fraction of its volume share.
        prior_weight: pull of the joint angles towards the frame's starting pose (per radian^2).
        relaxation: the exact loop's Gauss-Newton steps are over-relaxed by this factor (a rejected trial
            falls back with more damping), which speeds up EM's linear convergence.
        compact_fraction: the exact loop drops converged frames from its working batch once fewer than this
            fraction of it are still iterating.
        support_weight: extra pull on the joints of a segment with fewer voxels than its volume predicts, per
            missing voxel (see :func:`torchhand.estimate.mstep.prior_weights`).
        extra_variance: isotropic variance (m^2) added to each segment's fixed covariance (voxel noise).
        outlier_density: the background (outlier) component's density in the final stage
            (:func:`~torchhand.estimate.likelihood.background_log_density`): ``"diffuse"`` (uniform over at least
            twice the occupied volume, ``1 / (2 N v^3)``, or the box where that is larger: the default of the
            exact method), ``"box"`` (uniform over the voxels' bounding box grown by 1 cm: the paper's, the default
            of ``method="paper"``) or ``"occupied"`` (``1 / (N v^3)``, the data's own density: it explains a filled
            hand as well as the segments do, so its fit's log-likelihood does not peak at the hand; kept for
            comparison). None: the method's default (:attr:`density` resolves it). ``docs/likelihood.md`` has the
            measurements behind the choice.
        outlier_cap: the outlier weight's upper bound (1 = none).
        coarse_to_fine: extra variances (m^2) of stages run first, each to convergence, with the box outlier
            density: blurred segments widen the basin of convergence for far-off starts (``WIDE_BASIN``).
        voxel_size: voxel edge for the occupied density, a number or per frame ``(B,)`` (default: estimated
            from the voxels' spacing, :func:`~torchhand.estimate.likelihood.estimate_voxel_size`).
        damping: the exact loop's Levenberg-Marquardt damping (:data:`torchhand.solver.ECM_DAMPING`).
        forearm: the background includes a forearm term (:func:`~torchhand.estimate.likelihood.forearm_start`,
            :func:`~torchhand.estimate.likelihood.forearm_update`): a Gaussian beyond the wrist, fitted with the
            pose, that explains a forearm's dense voxels, which otherwise pull the palm towards them (the exact
            method; the paper's has none).
        box_start: with a final density other than the box and no ``coarse_to_fine`` stages, fit first with the
            box density (a stage run to convergence at ``extra_variance``): its basin of convergence is wider (the
            diffuse background takes the voxels an offset segment explains poorly, so they no longer pull it back).
        sparse_fraction: a frame with voxels is ``sparse`` when it has fewer than this fraction of the voxels the hand's
            volume predicts at the voxel size (:func:`~torchhand.estimate.likelihood.expected_voxels`, the voxel size
            from ``voxel_size`` or :func:`~torchhand.estimate.likelihood.estimate_voxel_size`); 0 switches the flag off.
            Visual hulls hold more voxels than the hand (about 1.7x in the demo), partial views fewer (0.5x with half of
            them dropped, 0.1x with 90%), and jitter makes the spacing estimate small, which raises the prediction up to
            5x for a 2 mm jitter on 3 mm voxels: the default 0.02 (about 180 voxels of 3 mm for the default hand) leaves
            all of these fitted and flags a frame of a few dozen voxels. A sparse frame is not fitted: like an empty one
            it keeps its starting pose (a few voxels do not determine 27 parameters, and a fit to them moves the hand
            centimetres and claims convergence), reported ``converged=False``. The spacing of a few scattered voxels
            overstates the voxel size: :func:`~torchhand.estimate.tracker.track` estimates it once per sequence, and a
            caller of :func:`ecm` with such frames should give ``voxel_size``.
    """

    method: str = "exact"
    max_iters: int = 30
    tol: float = 1e-2
    step_tol: float = 3e-3
    m_iters: int = 3
    outliers: bool = True
    outlier_weight: float = 0.05
    weight_floor: float = 0.25
    prior_weight: float = 1.0
    support_weight: float = 10.0
    relaxation: float = 1.5
    compact_fraction: float = 0.9
    extra_variance: float = 0.0
    outlier_density: str | None = None
    outlier_cap: float = 1.0
    coarse_to_fine: tuple[float, ...] = ()
    voxel_size: float | torch.Tensor | None = None
    damping: DampingPolicy = ECM_DAMPING
    sparse_fraction: float = 0.02
    stop: str = "gain"
    box_start: bool = True
    forearm: bool = True

    @property
    def density(self) -> str:
        """The background density in use: ``outlier_density``, or the method's default when None (``"box"`` for
        ``method="paper"``, ``"diffuse"`` for ``"exact"``)."""
        if self.outlier_density is not None:
            return self.outlier_density
        return "box" if self.method == "paper" else "diffuse"

    @classmethod
    def low_lag(cls, **overrides) -> ECMConfig:
        """The settings for tracking with less lag: ``stop="step"``, ``step_tol=1e-3``, ``max_iters=100`` (about
        twice the iterations of the defaults; ``torchhand bench --suite mismatch`` measures both), with
        ``overrides``."""
        return cls(**{"stop": "step", "step_tol": 1e-3, "max_iters": 100, **overrides})

    def __post_init__(self):
        if self.outlier_density is not None and self.outlier_density not in OUTLIER_DENSITIES:
            raise ValueError(
                f"ECMConfig.outlier_density: expected None or one of {OUTLIER_DENSITIES}, got {self.outlier_density!r}"
            )
        if self.method not in ("exact", "paper"):
            raise ValueError(f"ECMConfig.method: expected 'exact' or 'paper', got {self.method!r}")
        if self.stop not in ("gain", "step"):
            raise ValueError(f"ECMConfig.stop: expected 'gain' or 'step', got {self.stop!r}")
        if not self.sparse_fraction >= 0:
            raise ValueError(f"ECMConfig.sparse_fraction: expected a fraction >= 0, got {self.sparse_fraction!r}")


@dataclass
class ECMInfo:
    """Per-frame outcome of :func:`ecm`, all ``(B, ...)`` tensors.

    Attributes:
        iterations: ``(B,)`` EM iterations, all stages together.
        loglik: ``(B,)`` the final log-likelihood (0 for a frame not fitted: empty or sparse).
        converged: ``(B,)`` bool (False for a frame not fitted).
        empty: ``(B,)`` bool, the frame has no voxels (it keeps its starting pose).
        sparse: ``(B,)`` bool, the frame has voxels, but far fewer than the hand's volume predicts
            (``ECMConfig.sparse_fraction``): it keeps its starting pose too. An empty frame is ``empty``, not
            ``sparse``.
        weights: ``(B, K)`` the mixing weights (K = 17 with the outlier component).
        forearm: ``(B, 13)`` the forearm term's parameters in the points' frame (mean, covariance, log share of
            the background), None without the term: with ``weights`` they make the fit's model of the data
            (:func:`torchhand.nn.mixture_nll` takes both).
        quality: ``(B,)`` in ``[0, 1]``, higher is better: how well the voxels support the fitted hand
            (:func:`~torchhand.estimate.likelihood.fit_quality`: the least supported segment's voxels over those
            its volume predicts; 0 for a frame not fitted).
        lost: ``(B,)`` bool, a fitted frame whose ``quality`` is below
            :data:`~torchhand.estimate.likelihood.LOST_QUALITY` (the fit is not where the hand is; False for a
            frame not fitted). Unlike ``converged`` (the optimiser stopped) and ``loglik`` (its value depends on
            the frame's voxels), it says whether the result can be trusted.
    """

    iterations: torch.Tensor
    loglik: torch.Tensor
    converged: torch.Tensor
    empty: torch.Tensor
    sparse: torch.Tensor
    weights: torch.Tensor
    quality: torch.Tensor
    lost: torch.Tensor
    forearm: torch.Tensor | None = None


def check_model_dtype(model: HandModel, **tensors: torch.Tensor) -> None:
    """Raise :class:`~torchhand.errors.DTypeError` unless every tensor (given by name) has the model's dtype.

    The estimator computes in the model's dtype and casts nothing: float64 points with a float32 model (or the
    reverse) are an error that names both dtypes; convert one side (``model.to(dtype)`` or ``x.to(model.dtype)``).
    """
    for name, x in tensors.items():
        if x.dtype != model.dtype:
            raise DTypeError(
                f"{name}: expected {model.dtype} like the model, got {x.dtype} "
                f"(convert one side: model.to({x.dtype}) or {name}.to({model.dtype}))"
            )


@torch.no_grad()
def ecm(
    model: HandModel,
    points: torch.Tensor,
    mask: torch.Tensor,
    init: torch.Tensor,
    log_weights: torch.Tensor | None = None,
    config: ECMConfig | None = None,
) -> tuple[torch.Tensor, torch.Tensor, ECMInfo]:
    """Fit poses to voxel frames by ECM.

    Args:
        points: ``(B, N, 3)`` voxel centres; mask: ``(B, N)`` bool (padding False). ``N = 0`` (no voxels at
            all) makes every frame empty.
        init: ``(B, 27)`` starting poses. log_weights: ``(B, K)`` starting log mixing weights (default: by
            volume); K = 17 when ``config.outliers``. Points, poses and weights must have the model's dtype
            (:func:`check_model_dtype`) and its device.

    Returns:
        ``pose (B, 27)`` (within the joint limits), ``log_weights (B, K)`` to carry to the next frame, and an
        :class:`ECMInfo`. A frame without voxels keeps its starting pose and is flagged ``empty``; a frame with
        far fewer voxels than the hand's volume predicts keeps it too and is flagged ``sparse``
        (``ECMConfig.sparse_fraction``); neither is ``converged``. Each frame is fitted centred on its voxels'
        centroid, so the result does not depend on where the data lie (in float32 too, up to the rounding of
        the input coordinates).

    Autograd: ``ecm`` records no graph, whatever its inputs (it runs under ``torch.no_grad``, so its 30-odd
    iterations cost no graph memory); its outputs are detached. For gradients through a refinement use
    :class:`torchhand.nn.HandRefiner` (``backward="implicit"`` or ``"unroll"``), for a differentiable loss
    :func:`torchhand.nn.mixture_nll`.

    Raises:
        ShapeError, DTypeError, DeviceError: inputs of the wrong shape, dtype or device.
    """
    config = config or ECMConfig()
    check_tensor(points, "B N 3", "points")
    check_mask(mask, points)
    check_tensor(init, f"B {NUM_PARAMS}", "init")
    check_same_device(points, mask, init, model.lower, names=("points", "mask", "init", "model"))
    check_model_dtype(model, points=points, init=init)
    B = points.shape[0]
    if init.shape[0] != B:
        raise ShapeError(f"init: expected {B} poses like points, got {init.shape[0]}")
    K = NUM_COMPONENTS if config.outliers else NUM_SEGMENTS
    if log_weights is None:
        log_weights = initial_log_weights(model, B, config.outliers, config.outlier_weight)
    elif not isinstance(log_weights, torch.Tensor) or log_weights.shape != (B, K):
        got = tuple(log_weights.shape) if isinstance(log_weights, torch.Tensor) else type(log_weights).__name__
        raise ShapeError(f"log_weights: expected shape ({B}, {K}), got {got}")
    else:
        check_same_device(log_weights, model.lower, names=("log_weights", "model"))
        check_model_dtype(model, log_weights=log_weights)
    if points.shape[1] == 0:  # no voxels in any frame (every voxel dropped): one padding voxel, all frames empty
        points, mask = points.new_zeros(B, 1, 3), mask.new_zeros(B, 1)
    mask = mask.bool()
    n_valid = mask.sum(1)
    empty = n_valid == 0
    # centre each frame for numerical range (float32 quadratic forms); poses are shifted accordingly
    centre = (points * mask[..., None]).sum(1) / n_valid.clamp(min=1)[:, None]
    pts = (points - centre[:, None]) * mask[..., None]
    pose = model.clamp(init.clone())
    pose[:, PALM_T] = pose[:, PALM_T] - centre
    voxel_size = estimate_voxel_size(pts, mask) if config.voxel_size is None else config.voxel_size
    sparse = ~empty & (n_valid < config.sparse_fraction * expected_voxels(model, voxel_size))
    skip = empty | sparse  # not fitted: they keep the starting pose
    frames = Frames(voxel_features(pts), mask, pose.clone(), n_valid)
    loop = _loop_exact if config.method == "exact" else _loop_paper
    with_forearm = config.forearm and config.outliers and config.method == "exact"
    forearm = forearm_start(model, pose) if with_forearm else None
    iters = torch.zeros(B, dtype=torch.long, device=points.device)
    for stage, outlier_log in _stages(model, config, pts, mask, voxel_size):
        stage_frames = dataclasses.replace(frames, outlier_log=outlier_log)
        result = loop(model, stage_frames, stage, pose, log_weights, skip.clone(), forearm)
        pose, log_weights, forearm = result.pose, result.log_weights, result.forearm
        iters = iters + result.iterations
    background, _ = stage_frames.background(forearm)  # the final pose's quality, in the last stage's model
    ev = stage.config.extra_variance
    quality = pose_quality(model, stage_frames.features, mask, pose, log_weights, background, ev, voxel_size)
    quality = torch.where(skip, torch.zeros_like(quality), quality)
    pose[:, PALM_T] = pose[:, PALM_T] + centre
    pose = torch.where(skip[:, None], model.clamp(init), pose)
    loglik = torch.where(skip, torch.zeros_like(result.loglik), result.loglik)
    lost = ~skip & (quality < LOST_QUALITY)
    if forearm is not None:
        forearm = torch.cat([forearm[:, :3] + centre, forearm[:, 3:]], -1)  # in the points' frame
    info = ECMInfo(iters, loglik, result.converged & ~skip, empty, sparse, log_weights.exp(), quality, lost, forearm)
    return pose, log_weights, info


@dataclass(frozen=True)
class Stage:
    """The constants of one ECM stage, shared by all its frames.

    Attributes:
        config: the settings, with the stage's ``extra_variance``.
        floor: ``(K,)`` the mixing weights' floor.
        outlier_cap: the outlier weight's upper bound (None: none).
    """

    config: ECMConfig
    floor: torch.Tensor
    outlier_cap: float | None


@dataclass
class _EStep:
    """What one E-step at a pose gives: the kinematics, log-likelihood ``(B,)``, sufficient statistics, the joint
    prior's weights ``(B, 21)`` and the updated log mixing weights ``(B, K)``."""

    kinematics: HandState
    loglik: torch.Tensor
    stats: Statistics
    prior_weights: torch.Tensor
    log_weights: torch.Tensor
    forearm: torch.Tensor | None = None


def _stages(
    model: HandModel,
    config: ECMConfig,
    pts: torch.Tensor,
    mask: torch.Tensor,
    voxel_size: float | torch.Tensor,
) -> list[tuple[Stage, torch.Tensor | None]]:
    """The stages of a fit and their outlier log-densities ``(B,)``: each coarse-to-fine extra variance with the
    density uniform over the voxels' bounding box (wide basin), then ``config.extra_variance`` with the final
    density (``config.density``, with the voxel edge ``voxel_size``)."""
    box = final = None
    if config.outliers:
        box = outlier_log_density(pts, mask)
        final = background_log_density(pts, mask, config.density, voxel_size, box=box)
    floor = weight_floor(model, config)
    cap = config.outlier_cap if config.outliers and config.outlier_cap < 1 else None
    plan = [(box, ev) for ev in config.coarse_to_fine]
    if config.box_start and config.outliers and config.density != "box" and not plan:
        plan.append((box, config.extra_variance))  # the box density's wider basin first
    plan.append((final, config.extra_variance))
    stages = []
    for olog, ev in plan:
        cfg = config if ev == config.extra_variance else dataclasses.replace(config, extra_variance=ev)
        stages.append((Stage(cfg, floor, cap), olog))
    return stages


def _counts(resp, resp_out):
    counts = resp.sum(-1)
    return counts if resp_out is None else torch.cat([counts, resp_out.sum(-1, keepdim=True)], -1)


def _e_step(
    model: HandModel,
    frames: Frames,
    stage: Stage,
    pose: torch.Tensor,
    log_weights: torch.Tensor,
    jacobians: Jacobians,
    forearm: torch.Tensor | None = None,
) -> _EStep:
    """The E-step of ``frames`` at ``pose (B, 27)`` with ``log_weights (B, K)`` (and the forearm term's
    parameters ``(B, 13)``), and what follows from it."""
    config = stage.config
    st = model.state(pose, jacobians, check=False)
    P, logdet = segment_precisions(model, st.T_world_segment[..., :3, :3], config.extra_variance)
    background, share = frames.background(forearm)
    resp, resp_out, ll = e_step_kn(frames.features, frames.mask, st.means, P, logdet, log_weights, background)
    if forearm is not None:  # the forearm term's conditional maximisation, beside the mixing weights'
        palm_y = st.T_world_segment[:, 0, :3, 1]
        wrist = st.keypoints[:, 0]
        forearm = forearm_update(frames.features[..., 6:9], resp_out * share, resp_out, wrist, palm_y, forearm)
    stats = sufficient_statistics_kn(frames.features, resp)
    pw = prior_weights(model, stats.counts, config.prior_weight, config.support_weight)
    new_lw = update_log_weights(_counts(resp, resp_out), stage.floor, stage.outlier_cap)
    return _EStep(st, ll, stats, pw, new_lw, forearm)


def _loop_exact(
    model: HandModel,
    frames: Frames,
    stage: Stage,
    pose: torch.Tensor,
    log_weights: torch.Tensor,
    done: torch.Tensor,
    forearm: torch.Tensor | None = None,
) -> StageResult:
    """Levenberg-Marquardt on the EM surrogate, one forward kinematics per iteration.

    Each iteration evaluates the trial pose's E-step; the observed-data log-posterior decides acceptance. An
    accepted trial's sufficient statistics give the exact M-step objective, linearised at the trial with the
    same kinematics; a damped Gauss-Newton step on it proposes the next trial. A rejected trial is retried from
    the last accepted linearisation with more damping, so the objective never decreases. The damping follows
    ``config.damping``.

    Converged elements leave the working set: when fewer than ``compact_fraction`` of it are still active, the
    batch is compacted, so a few hard frames do not keep the whole batch iterating. ``done (B,)`` flags the
    frames not to fit (the empty and sparse ones).
    """
    config = stage.config
    B = pose.shape[0]
    dev, dt = pose.device, pose.dtype
    result = StageResult(
        pose=pose.clone(),
        log_weights=log_weights.clone(),
        loglik=torch.full((B,), -math.inf, dtype=dt, device=dev),
        iterations=torch.zeros(B, dtype=torch.long, device=dev),
        converged=torch.zeros(B, dtype=torch.bool, device=dev),
        forearm=None if forearm is None else forearm.clone(),
    )
    W = (~done).nonzero().squeeze(1)  # the working set: indices into the batch
    frames = frames.select(W)
    state = ExactState(
        lm_start(pose[W], config.damping),
        log_weights[W],
        torch.full((len(W),), -math.inf, dtype=dt, device=dev),
        None if forearm is None else forearm[W],
    )
    for _ in range(config.max_iters if len(W) else 0):
        state, step = _exact_iteration(model, frames, stage, state)
        lm = state.lm
        if bool(lm.converged.all()):
            break
        trial = model.clamp(retract_pose(lm.x_accepted, step * config.relaxation))
        lm.x = torch.where(lm.converged[:, None], lm.x_accepted, trial)
        still = lm.active
        if int(still.sum()) < config.compact_fraction * len(W):
            _write_back(result, W, state)
            keep = still.nonzero().squeeze(1)
            W, frames, state = W[keep], frames.select(keep), state.select(keep)
    _write_back(result, W, state)
    return result


def _exact_iteration(model: HandModel, frames: Frames, stage: Stage, state: ExactState):
    """Evaluate the trial ``state.lm.x``, accept or reject it, and propose the next step ``(B, 27)`` from the
    accepted linearisation. Returns the new state (convergence decided) and the step."""
    config = stage.config
    lm = state.lm
    pose = lm.x
    e = _e_step(model, frames, stage, pose, state.log_weights, "segments", state.forearm)
    objective = e.loglik + joint_prior_logpdf(pose, frames.prior_pose, e.prior_weights)
    objective_fn = ExactObjective(model, e.stats, frames.prior_pose, e.prior_weights, config.extra_variance)
    r, J = objective_fn(pose, e.kinematics)
    gain = (objective - (-lm.cost)) / frames.n_valid.clamp(min=1)  # per voxel, over the accepted objective
    lm, accept = lm_update(lm, pose, -objective, r, J, config.damping)
    log_weights = torch.where(accept[:, None], e.log_weights, state.log_weights)
    loglik = torch.where(accept, e.loglik, state.loglik)
    step = lm_step(lm, model.lower, model.upper)
    small = step.abs().amax(-1) < config.step_tol
    if config.stop == "gain":
        small = small & (gain < config.tol)
    lm.converged = lm.converged | (accept & small) | lm.stalled(config.damping)
    forearm = None if state.forearm is None else torch.where(accept[:, None], e.forearm, state.forearm)
    return ExactState(lm, log_weights, loglik, forearm), step


def _write_back(result: StageResult, W: torch.Tensor, state: ExactState) -> None:
    """Copy the working set's state into the stage's result at the batch indices ``W``."""
    result.pose[W], result.log_weights[W], result.loglik[W] = state.lm.x_accepted, state.log_weights, state.loglik
    result.iterations[W], result.converged[W] = state.lm.iterations, state.lm.converged
    if state.forearm is not None:
        result.forearm[W] = state.forearm


def _loop_paper(
    model: HandModel,
    frames: Frames,
    stage: Stage,
    pose: torch.Tensor,
    log_weights: torch.Tensor,
    done: torch.Tensor,
    forearm: None = None,
) -> StageResult:
    """The paper's loop: E-step, then the clamp / extract / project M-step run to its own convergence.

    ``done (B,)`` flags the frames not to fit (the empty and sparse ones); a frame is done once its
    log-likelihood changes by less than ``tol`` per voxel and no pose parameter moves by more than ``step_tol``.
    """
    config = stage.config
    B = pose.shape[0]
    dev, dt = pose.device, pose.dtype
    result = StageResult(
        pose=pose,
        log_weights=log_weights,
        loglik=torch.full((B,), -math.inf, dtype=dt, device=dev),
        iterations=torch.zeros(B, dtype=torch.long, device=dev),
        converged=torch.zeros(B, dtype=torch.bool, device=dev),
    )
    for _ in range(config.max_iters):
        result, conv = _paper_iteration(model, frames, stage, result, ~done)
        done = done | conv
        if bool(done.all()):
            break
    return result


def _paper_iteration(model: HandModel, frames: Frames, stage: Stage, result: StageResult, active: torch.Tensor):
    """One E-step and paper M-step of the ``active (B,)`` frames; returns the new result and the frames that
    converged in it."""
    config = stage.config
    pose = result.pose
    e = _e_step(model, frames, stage, pose, result.log_weights, "none")
    new_pose, _ = paper_m_step(model, pose, e.stats, frames.prior_pose, e.prior_weights, config.m_iters)
    step = (new_pose - pose).abs().amax(-1)
    dll = (e.loglik - result.loglik).abs() / frames.n_valid.clamp(min=1)
    conv = active & (dll < config.tol) & (step < config.step_tol)
    new = StageResult(
        pose=torch.where(active[:, None], new_pose, pose),
        log_weights=torch.where(active[:, None], e.log_weights, result.log_weights),
        loglik=torch.where(active, e.loglik, result.loglik),
        iterations=result.iterations + active.long(),
        converged=result.converged | conv,
    )
    return new, conv


def weight_floor(model: HandModel, config: ECMConfig) -> torch.Tensor:
    """The mixing weights' floor ``(K,)`` of :func:`ecm`'s stages and :func:`ecm_step`:
    :func:`~torchhand.estimate.likelihood.mixing_weight_floor` with ``config``'s outliers and fractions."""
    return mixing_weight_floor(model, config.outliers, config.outlier_weight, config.weight_floor)


def ecm_step(
    model: HandModel,
    features: torch.Tensor,
    mask: torch.Tensor,
    pose: torch.Tensor,
    log_weights: torch.Tensor,
    prior_pose: torch.Tensor,
    outlier_log: torch.Tensor | None = None,
    config: ECMConfig | None = None,
    damping: float | torch.Tensor = 1e-3,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One ECM iteration as a pure tensor function: the E-step at ``pose``, the mixing-weight update, and one
    damped Gauss-Newton step of the exact M-step (no acceptance test, no convergence test).

    The iteration :func:`ecm`'s exact loop is built from, without its bookkeeping: no data-dependent control
    flow and no host sync, so it is differentiable (``torchhand.nn.HandRefiner(backward="unroll")`` runs
    autograd through it) and compiles with ``torch.compile(fullgraph=True)`` (value checks off).

    Args:
        features: ``(B, N, 10)`` :func:`~torchhand.estimate.mixture.voxel_features` of the (centred) voxels;
            mask ``(B, N)`` bool.
        pose: ``(B, 27)``; log_weights ``(B, K)``; prior_pose ``(B, 27)`` where the joint prior pulls.
        outlier_log: ``(B,)`` the outlier component's log-density (K = 17).
        config: the stage's settings (``extra_variance``, ``prior_weight``, ``support_weight``, floors, cap).
        damping: the Marquardt damping of the step, a number or ``(B,)``.

    Returns:
        ``pose (B, 27)`` after the step (clamped into the limits; parameters on a limit pushed outwards are held),
        ``log_weights (B, K)`` of the E-step and ``loglik (B,)`` at the input pose.
    """
    config = config or ECMConfig()
    st = model.state(pose, "segments", check=False)
    P, logdet = segment_precisions(model, st.T_world_segment[..., :3, :3], config.extra_variance)
    resp, resp_out, ll = e_step_kn(features, mask, st.means, P, logdet, log_weights, outlier_log)
    stats = sufficient_statistics_kn(features, resp)
    pw = prior_weights(model, stats.counts, config.prior_weight, config.support_weight)
    cap = config.outlier_cap if config.outliers and config.outlier_cap < 1 else None
    new_lw = update_log_weights(_counts(resp, resp_out), weight_floor(model, config), cap)
    r, J = ExactObjective(model, stats, prior_pose, pw, config.extra_variance)(pose, st)
    g = (J.transpose(-1, -2) @ r[..., None]).squeeze(-1)
    H = J.transpose(-1, -2) @ J
    diag = torch.diagonal(H, dim1=-2, dim2=-1)
    eps = 1e-9 * diag.mean(-1, keepdim=True).clamp(min=1e-30) + 1e-30
    lam = torch.as_tensor(damping, dtype=pose.dtype, device=pose.device).expand(pose.shape[0])
    Hd = H + torch.diag_embed(lam[:, None] * (diag + eps) + eps)
    tol = 1e-9 * (1 + pose.detach().abs())
    fixed = ((pose <= model.lower + tol) & (g > 0)) | ((pose >= model.upper - tol) & (g < 0))
    free = (~fixed).to(H.dtype)
    Hd = Hd * free[:, :, None] * free[:, None, :] + torch.diag_embed(1 - free)
    L, failed = torch.linalg.cholesky_ex(Hd)
    step = -torch.cholesky_solve((g * free)[..., None], L).squeeze(-1)
    step = torch.where((failed == 0)[:, None], step, torch.zeros_like(step))  # no step where the factor failed
    return model.clamp(retract_pose(pose, step)), new_lw, ll
