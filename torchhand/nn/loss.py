"""The differentiable self-supervised loss: the observed-data negative log-likelihood of voxels under the hand.

The model is the estimator's (:mod:`torchhand.estimate.mixture`, :func:`torchhand.estimate.em.ecm`): the 16
segment Gaussians of the posed hand plus a uniform outlier component, mixed with weights ``w (B, K)``,

``nll = - sum_n mask_n log( sum_k w_k N(x_n; mu_k, Sigma_k + v I) + w_out u )``

with ``u`` the outlier density (uniform over the voxels' bounding box grown by 1 cm, or over the occupied volume)
and ``v`` an optional isotropic extra variance. It is written with out-of-place operations only (``logsumexp``
over the components), so autograd gives first and second derivatives with respect to the pose, the points and
the hand's shape (the model's segment means and covariances, learnable with ``HandModel(learnable_shape=True)``):
``torch.autograd.gradcheck`` and ``gradgradcheck`` pass in float64 (``tests/test_nn_loss.py``).

Shapes: B frames (any leading dims ``...``), N voxels (padded, ``mask (..., N)``), K = 16 components (17 with the
outlier component).
"""

from __future__ import annotations

import torch
from torch import nn

from torchhand.errors import DTypeError, ShapeError, TorchhandError, check_same_device, check_tensor
from torchhand.estimate.likelihood import (
    FOREARM_PARAMS,
    OUTLIER_DENSITIES,
    background_log_density,
    background_with_forearm,
    initial_log_weights,
    segment_precisions,
)
from torchhand.estimate.mixture import log_gaussians_kn, voxel_features
from torchhand.hand.model import HandModel
from torchhand.layout import NUM_COMPONENTS, NUM_PARAMS, NUM_SEGMENTS

__all__ = ["mixture_nll", "mixture_loglik", "MixtureLoss"]

_REDUCTIONS = ("none", "mean", "sum")


def _check(model, pose, points, mask, log_weights):
    if not isinstance(model, HandModel):
        raise TorchhandError(f"model: expected a HandModel, got {type(model).__name__}")
    check_tensor(pose, f"... {NUM_PARAMS}", "pose")
    check_tensor(points, "... N 3", "points")
    lead_pose, lead_pts = pose.shape[:-1], points.shape[:-2]
    if lead_pose != lead_pts:
        raise ShapeError(f"points: expected leading dims {tuple(lead_pose)} like pose, got {tuple(lead_pts)}")
    if not isinstance(mask, torch.Tensor) or mask.shape != points.shape[:-1]:
        got = tuple(mask.shape) if isinstance(mask, torch.Tensor) else type(mask).__name__
        raise ShapeError(f"mask: expected shape {tuple(points.shape[:-1])} matching points, got {got}")
    if mask.dtype != torch.bool:
        raise DTypeError(f"mask: expected a bool tensor, got {mask.dtype}")
    check_same_device(pose, points, mask, model.lower, names=("pose", "points", "mask", "model"))
    if log_weights is not None:
        check_tensor(log_weights, "... K", "log_weights")
        if log_weights.shape[:-1] != lead_pose or log_weights.shape[-1] not in (NUM_SEGMENTS, NUM_COMPONENTS):
            raise ShapeError(
                f"log_weights: expected shape {(*lead_pose, NUM_COMPONENTS)} (or {NUM_SEGMENTS} components without "
                f"outliers), got {tuple(log_weights.shape)}"
            )
        check_same_device(log_weights, model.lower, names=("log_weights", "model"))


def _to_model_dtype(model, name, x):
    """Inputs in the model's dtype; under autocast a lower-precision input (a network's bfloat16 / float16
    output) is cast up, since the loss runs in the model's dtype."""
    if x.dtype == model.dtype:
        return x
    if torch.is_autocast_enabled(x.device.type) and x.dtype in (torch.bfloat16, torch.float16):
        return x.to(model.dtype)
    raise DTypeError(
        f"{name}: expected {model.dtype} like the model, got {x.dtype} "
        f"(convert one side: model.to({x.dtype}) or {name}.to({model.dtype}))"
    )


def mixture_loglik(
    model: HandModel,
    pose: torch.Tensor,
    points: torch.Tensor,
    mask: torch.Tensor,
    log_weights: torch.Tensor | None = None,
    outliers: bool = True,
    outlier_weight: float = 0.05,
    outlier_density: str = "diffuse",
    voxel_size: float | torch.Tensor | None = None,
    extra_variance: float = 0.0,
    centre: bool = True,
    forearm: torch.Tensor | None = None,
) -> torch.Tensor:
    """Per-voxel log-likelihoods ``(..., N)`` (0 on padding) of ``points`` under the hand at ``pose``.

    The arguments are those of :func:`mixture_nll`; ``mixture_nll = -mixture_loglik(...).sum(-1)``.
    """
    _check(model, pose, points, mask, log_weights)
    if outlier_density not in OUTLIER_DENSITIES:
        raise TorchhandError(f"outlier_density: expected one of {OUTLIER_DENSITIES}, got {outlier_density!r}")
    if not extra_variance >= 0:
        raise TorchhandError(f"extra_variance: expected a variance >= 0 (m^2), got {extra_variance!r}")
    K = NUM_COMPONENTS if outliers else NUM_SEGMENTS
    if log_weights is not None and log_weights.shape[-1] != K:
        raise ShapeError(f"log_weights: expected {K} components (outliers={outliers}), got {log_weights.shape[-1]}")
    lead, N = pose.shape[:-1], points.shape[-2]
    if forearm is not None:
        if not outliers:
            raise TorchhandError("forearm: the forearm term is part of the background; expected outliers=True")
        if not isinstance(forearm, torch.Tensor) or forearm.shape != (*lead, FOREARM_PARAMS):
            got = tuple(forearm.shape) if isinstance(forearm, torch.Tensor) else type(forearm).__name__
            raise ShapeError(f"forearm: expected shape {(*lead, FOREARM_PARAMS)}, got {got}")
        forearm = _to_model_dtype(model, "forearm", forearm).reshape(-1, FOREARM_PARAMS)
    device_type = points.device.type
    pose = _to_model_dtype(model, "pose", pose)
    points = _to_model_dtype(model, "points", points)
    if log_weights is not None:
        log_weights = _to_model_dtype(model, "log_weights", log_weights)
    with torch.autocast(device_type, enabled=False):
        pose = pose.reshape(-1, NUM_PARAMS)
        pts = points.reshape(-1, N, 3)
        m = mask.reshape(-1, N)
        B = pose.shape[0]
        mf = m.to(pts.dtype)[..., None]
        pts = pts * mf  # padding at the origin, whatever it held
        st = model.state(pose, "none", check=False, analytical_grad=False)
        means = st.means
        if centre:  # centred on the voxels' centroid (float32 range); the value does not change
            c = pts.sum(1) / mf.sum(1).clamp(min=1)
            pts = (pts - c[:, None]) * mf
            means = means - c[:, None]
            if forearm is not None:
                forearm = torch.cat([forearm[:, :3] - c, forearm[:, 3:]], -1)
        P, logdet = segment_precisions(model, st.T_world_segment[..., :3, :3], extra_variance)
        if log_weights is None:
            log_weights = initial_log_weights(model, B, outliers, outlier_weight)
        else:
            log_weights = log_weights.reshape(B, K)
        logp = log_gaussians_kn(voxel_features(pts), means, P, logdet, log_weights[:, :NUM_SEGMENTS])  # (B, 16, N)
        if outliers:
            out = background_log_density(pts, m, outlier_density, voxel_size)  # (B,)
            if forearm is None:
                out = out[:, None].expand(B, N)
            else:
                out, _ = background_with_forearm(pts, out, forearm)  # (B, N)
            logp = torch.cat([logp, (log_weights[:, NUM_SEGMENTS, None] + out)[:, None]], 1)
        ll = torch.logsumexp(logp, 1)
        ll = torch.where(m, ll, torch.zeros_like(ll))
    return ll.reshape(*lead, N)


def mixture_nll(
    model: HandModel,
    pose: torch.Tensor,
    points: torch.Tensor,
    mask: torch.Tensor,
    log_weights: torch.Tensor | None = None,
    outliers: bool = True,
    outlier_weight: float = 0.05,
    outlier_density: str = "diffuse",
    voxel_size: float | torch.Tensor | None = None,
    extra_variance: float = 0.0,
    centre: bool = True,
    forearm: torch.Tensor | None = None,
) -> torch.Tensor:
    """Observed-data negative log-likelihood ``(...)`` of voxel frames under the hand at ``pose``.

    Args:
        model: the hand (its dtype is the computation's).
        pose: ``(..., 27)`` poses.
        points: ``(..., N, 3)`` voxel centres, mask: ``(..., N)`` bool (padding False; a frame without voxels has
            loss 0).
        log_weights: ``(..., K)`` log mixing weights, K = 17 with ``outliers`` (the outlier last), else 16
            (default: the segments' volume shares and ``outlier_weight``, :func:`~torchhand.estimate.em.ecm`'s
            start; pass ``ecm``'s returned weights to score its fit).
        outliers: include the uniform outlier component.
        outlier_density: the background density
            (:func:`~torchhand.estimate.likelihood.background_log_density`): ``"diffuse"`` (the default, as
            :func:`~torchhand.estimate.em.ecm`'s exact method: at least ``1 / (2 N v^3)`` with the voxel edge
            ``voxel_size``, which when None is estimated from the detached points, a constant of the data),
            ``"box"`` (uniform over the voxels' bounding box grown by 1 cm; differentiable in the points) or
            ``"occupied"`` (at least ``1 / (N v^3)``).
        extra_variance: isotropic variance (m^2) added to every segment's covariance (the estimator's
            coarse-to-fine blur; ``WIDE_BASIN`` values widen the loss's basin too).
        centre: compute on points and means shifted by each frame's voxel centroid (the same value; the float32
            quadratic forms stay accurate far from the origin).
        forearm: ``(..., 13)`` the forearm term of the background
            (:func:`~torchhand.estimate.likelihood.background_with_forearm`): pass ``ecm``'s ``info.forearm`` with
            its weights to score its fit (None: the background without it).

    Returns:
        ``(...)`` the negative log-likelihood summed over the valid voxels, in the model's dtype. Differentiable
        (twice) in ``pose``, ``points`` and the model's shape; no in-place operation on any tensor autograd
        saves. Under ``torch.autocast`` it runs in the model's dtype (lower-precision inputs are cast up).

    Raises:
        ShapeError, DTypeError, DeviceError, NonFiniteError (value checks: off with
        :func:`torchhand.errors.value_checks`, skipped under ``torch.compile`` and ``torch.func`` transforms, so
        ``vmap``, ``jacrev`` and ``torch.compile(fullgraph=True)`` of the loss work as it is), TorchhandError: bad
        options.
    """
    return -mixture_loglik(
        model, pose, points, mask, log_weights, outliers, outlier_weight, outlier_density, voxel_size,
        extra_variance, centre, forearm,
    ).sum(-1)  # fmt: skip


class MixtureLoss(nn.Module):
    """:func:`mixture_nll` as a module: holds the hand (so ``.to()`` moves it) and the loss options.

    ``MixtureLoss(model=None, reduction="mean", per_voxel=False, **options)``; ``forward(pose (..., 27),
    points (..., N, 3), mask (..., N), log_weights=None)`` returns the loss reduced over the frames: ``"mean"``,
    ``"sum"`` or ``"none"`` (``(...)``). With ``per_voxel`` each frame's loss is divided by its number of valid
    voxels (frames of different sizes weigh alike). ``options`` are :func:`mixture_nll`'s keyword arguments.
    """

    def __init__(self, model: HandModel | None = None, reduction: str = "mean", per_voxel: bool = False, **options):
        super().__init__()
        if reduction not in _REDUCTIONS:
            raise TorchhandError(f"reduction: expected one of {_REDUCTIONS}, got {reduction!r}")
        self.model = HandModel() if model is None else model
        self.reduction, self.per_voxel, self.options = reduction, per_voxel, dict(options)

    def forward(
        self, pose: torch.Tensor, points: torch.Tensor, mask: torch.Tensor, log_weights: torch.Tensor | None = None
    ) -> torch.Tensor:
        loss = mixture_nll(self.model, pose, points, mask, log_weights, **self.options)
        if self.per_voxel:
            loss = loss / mask.sum(-1).clamp(min=1).to(loss.dtype)
        if self.reduction == "mean":
            return loss.mean()
        return loss.sum() if self.reduction == "sum" else loss

    def extra_repr(self) -> str:
        return f"reduction={self.reduction!r}, per_voxel={self.per_voxel}, options={self.options}"
