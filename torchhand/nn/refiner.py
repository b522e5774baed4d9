"""HandRefiner: batched ECM pose refinement as an ``nn.Module``, with a chosen gradient contract.

A network predicts rough poses (or keypoints) from voxels; the refiner fits the hand to the voxels from there
(:func:`torchhand.estimate.em.ecm`, coarse-to-fine from rough starts by default) and returns the refined pose,
its keypoints and the fit's outcome per frame (``converged``: the optimiser stopped; ``quality`` and ``lost``:
whether the fit is where the hand is). How gradients pass through the fit is the ``backward`` setting
(:mod:`torchhand.nn.implicit`): ``"none"`` (detached, the default: test-time refinement, pseudo-labels),
``"implicit"`` (implicit function theorem at the optimum) or ``"unroll"`` (the last ``k`` iterations).
"""

from __future__ import annotations

import contextlib
import dataclasses
from dataclasses import dataclass

import torch
from torch import nn

from torchhand.errors import DTypeError, ShapeError, TorchhandError, check_same_device, check_tensor
from torchhand.estimate.em import WIDE_BASIN, ECMConfig, ECMInfo, ecm
from torchhand.estimate.likelihood import (
    LOST_QUALITY,
    background_log_density,
    estimate_voxel_size,
    pose_quality,
)
from torchhand.estimate.mixture import voxel_features
from torchhand.hand.model import HandModel
from torchhand.layout import NUM_KEYPOINTS, NUM_PARAMS, PALM_T
from torchhand.nn.implicit import (
    BACKWARD_MODES,
    HESSIANS,
    PosteriorConstants,
    gauss_newton_hessian,
    hessian,
    implicit_step,
    negative_log_posterior,
    newton_polish,
    posterior_constants,
    unrolled_steps,
)
from torchhand.nn.loss import mixture_loglik

__all__ = ["HandRefiner", "RefinerResult", "refiner_config"]


def refiner_config(**changes) -> ECMConfig:
    """The refiner's default ECM settings: the exact M-step with the coarse-to-fine stages on
    (:data:`~torchhand.estimate.em.WIDE_BASIN`: blurred segments first, for single frames from rough starts such
    as a network's output), then ``changes``."""
    return dataclasses.replace(ECMConfig(method="exact", coarse_to_fine=WIDE_BASIN), **changes)


@dataclass
class RefinerResult:
    """The refined frames, all batched like the input (leading dims ``...``).

    Attributes:
        pose: ``(..., 27)`` the refined pose (with a graph back to the inputs for ``backward`` other than
            ``"none"``).
        keypoints: ``(..., 21, 3)`` its keypoints (same graph).
        loglik: ``(...)`` the observed-data log-likelihood of the voxels at ``pose`` (detached; 0 for a frame not
            fitted).
        converged: ``(...)`` bool, the fit converged (False for empty or sparse frames, which keep their start):
            the optimiser stopped, which says nothing of where it stopped. A fit left far from the voxels converges
            too; ``lost`` says that.
        quality: ``(...)`` in ``[0, 1]``, higher is better: how well the voxels support the refined hand
            (:func:`~torchhand.estimate.likelihood.fit_quality` from one E-step at ``pose`` with ``log_weights``:
            the least supported segment's voxels over those its volume predicts; 0 for a frame not fitted).
        lost: ``(...)`` bool, a fitted frame whose ``quality`` is below
            :data:`~torchhand.estimate.likelihood.LOST_QUALITY`: the fit is not where the hand is (a start too far
            from the voxels, a wrong basin). The flag to filter pseudo-labels with (False for a frame not fitted).
        iterations: ``(...)`` ECM iterations (plus polishing Newton iterations).
        log_weights: ``(..., K)`` the converged mixing weights (detached).
        info: the :class:`~torchhand.estimate.em.ECMInfo` of the fit (flat batch).
        constants: what the refined objective held fixed (:class:`~torchhand.nn.implicit.PosteriorConstants`,
            flat batch; None without polishing or the implicit mode).
    """

    pose: torch.Tensor
    keypoints: torch.Tensor
    loglik: torch.Tensor
    converged: torch.Tensor
    quality: torch.Tensor
    lost: torch.Tensor
    iterations: torch.Tensor
    log_weights: torch.Tensor
    info: ECMInfo
    constants: PosteriorConstants | None = None


class HandRefiner(nn.Module):
    """Pose refinement of voxel frames by ECM, differentiable as ``backward`` says.

    Args:
        model: the hand (a :class:`~torchhand.hand.model.HandModel`; default: the default right hand, float32). It
            is a submodule: ``.to()`` moves it, its state_dict (and learnable shape) is the refiner's.
        backward: the gradient contract, one of ``"none"``, ``"implicit"``, ``"unroll"`` (module
            :mod:`torchhand.nn.implicit`).
        config: ECM settings (default :func:`refiner_config`: coarse-to-fine on). Its forearm term
            (``ECMConfig.forearm``) is used with ``backward="none"`` and no polishing only: the gradient modes
            differentiate :func:`~torchhand.nn.mixture_nll`'s model of the data, whose background then has none.
        prior: a :class:`~torchhand.hand.prior.PosePrior` whose ``energy`` (times ``prior_scale``) joins the
            refined objective: the ECM solution is then polished by Newton steps on the log-posterior with it.
        hessian: the implicit mode's Hessian, ``"exact"`` (double backward) or ``"gauss-newton"`` (the M-step's
            ``J^T J``: cheaper, approximate).
        unroll_steps: the iterations the ``"unroll"`` mode records.
        polish_iters: Newton iterations on the log-posterior after ECM (default: 6 for ``"implicit"`` or with a
            prior, where the result must be a stationary point of the objective, else 0).
    """

    def __init__(
        self,
        model: HandModel | None = None,
        backward: str = "none",
        config: ECMConfig | None = None,
        prior=None,
        prior_scale: float = 1.0,
        hessian: str = "exact",
        unroll_steps: int = 3,
        polish_iters: int | None = None,
    ):
        super().__init__()
        if backward not in BACKWARD_MODES:
            raise TorchhandError(f"backward: expected one of {BACKWARD_MODES}, got {backward!r}")
        if hessian not in HESSIANS:
            raise TorchhandError(f"hessian: expected one of {HESSIANS}, got {hessian!r}")
        if not (isinstance(unroll_steps, int) and unroll_steps >= 1):
            raise TorchhandError(f"unroll_steps: expected an integer >= 1, got {unroll_steps!r}")
        if model is not None and not isinstance(model, HandModel):
            raise TorchhandError(f"model: expected a HandModel, got {type(model).__name__}")
        self.model = HandModel() if model is None else model
        self.backward = backward
        self.config = refiner_config() if config is None else config
        self.prior = prior
        self.prior_scale = float(prior_scale)
        self.hessian = hessian
        self.unroll_steps = unroll_steps
        if polish_iters is None:
            polish_iters = 6 if (backward == "implicit" or prior is not None) else 0
        self.polish_iters = int(polish_iters)

    def extra_repr(self) -> str:
        return f"backward={self.backward!r}, hessian={self.hessian!r}, polish_iters={self.polish_iters}"

    # ------------------------------------------------------------------ inputs
    def _cast(self, name: str, x: torch.Tensor) -> torch.Tensor:
        """An input in the model's dtype; under autocast a 16-bit input is cast up (the fit runs in the model's
        dtype: 16-bit kinematics and quadratic forms would be millimetres off)."""
        if x.dtype == self.model.dtype:
            return x
        if torch.is_autocast_enabled(x.device.type) and x.dtype in (torch.bfloat16, torch.float16):
            return x.to(self.model.dtype)
        raise DTypeError(f"{name}: expected {self.model.dtype} like the model, got {x.dtype} (use refiner.to(dtype))")

    def _inputs(self, points, mask, init_pose, init_keypoints):
        check_tensor(points, "... N 3", "points")
        lead, N = points.shape[:-2], points.shape[-2]
        if not isinstance(mask, torch.Tensor) or mask.shape != points.shape[:-1]:
            got = tuple(mask.shape) if isinstance(mask, torch.Tensor) else type(mask).__name__
            raise ShapeError(f"mask: expected shape {tuple(points.shape[:-1])} matching points, got {got}")
        if (init_pose is None) == (init_keypoints is None):
            raise TorchhandError("HandRefiner: give exactly one of init_pose (..., 27) and init_keypoints (..., 21, 3)")
        check_same_device(points, mask, self.model.lower, names=("points", "mask", "model"))
        points = self._cast("points", points).reshape(-1, N, 3)
        mask = mask.reshape(-1, N).bool()
        if init_pose is not None:
            check_tensor(init_pose, f"... {NUM_PARAMS}", "init_pose")
            if init_pose.shape[:-1] != lead:
                raise ShapeError(f"init_pose: expected shape {(*lead, NUM_PARAMS)}, got {tuple(init_pose.shape)}")
            check_same_device(init_pose, points, names=("init_pose", "points"))
            init = self._cast("init_pose", init_pose).reshape(-1, NUM_PARAMS)
        else:
            check_tensor(init_keypoints, f"... {NUM_KEYPOINTS} 3", "init_keypoints")
            if init_keypoints.shape[:-2] != lead:
                raise ShapeError(
                    f"init_keypoints: expected shape {(*lead, NUM_KEYPOINTS, 3)}, got {tuple(init_keypoints.shape)}"
                )
            check_same_device(init_keypoints, points, names=("init_keypoints", "points"))
            kp = self._cast("init_keypoints", init_keypoints).reshape(-1, NUM_KEYPOINTS, 3)
            with torch.no_grad():  # inverse kinematics gives the start; a start carries no gradient to keypoints
                init = self.model.fit_keypoints(kp.detach())
        return lead, points, mask, init

    # ------------------------------------------------------------------ forward
    def forward(
        self,
        points: torch.Tensor,
        mask: torch.Tensor,
        init_pose: torch.Tensor | None = None,
        init_keypoints: torch.Tensor | None = None,
    ) -> RefinerResult:
        """Refine ``points (..., N, 3)``, ``mask (..., N)`` from ``init_pose (..., 27)`` or (by inverse
        kinematics, :meth:`HandModel.fit_keypoints`) from ``init_keypoints (..., 21, 3)``.

        Inputs in the model's dtype and on its device (16-bit inputs under autocast are cast up). Returns a
        :class:`RefinerResult`; with ``backward="implicit"`` or ``"unroll"`` its ``pose`` and ``keypoints`` carry
        gradients to ``points``, ``init_pose`` and the model's learnable shape (``init_keypoints`` give a start
        without gradient).
        """
        grad = contextlib.nullcontext() if self.backward != "none" else torch.no_grad()
        with grad:
            lead, points, mask, init = self._inputs(points, mask, init_pose, init_keypoints)
            with torch.autocast(points.device.type, enabled=False):
                out = self._refine(points, mask, init)
        shape = lambda t, tail=(): t.reshape(*lead, *tail)  # noqa: E731
        return RefinerResult(
            pose=shape(out["pose"], (NUM_PARAMS,)),
            keypoints=shape(out["keypoints"], (NUM_KEYPOINTS, 3)),
            loglik=shape(out["loglik"]),
            converged=shape(out["converged"]),
            quality=shape(out["quality"]),
            lost=shape(out["lost"]),
            iterations=shape(out["iterations"]),
            log_weights=shape(out["log_weights"], (out["log_weights"].shape[-1],)),
            info=out["info"],
            constants=out["constants"],
        )

    def _refine(self, points, mask, init):
        model, cfg = self.model, self.config
        with torch.no_grad():
            start = init.detach()
            voxel_size = cfg.voxel_size
            if voxel_size is None:
                voxel_size = estimate_voxel_size(points.detach(), mask)
            voxel_size = torch.as_tensor(voxel_size, dtype=points.dtype, device=points.device).expand(points.shape[0])
            # the gradient modes differentiate the loss's model of the data, which holds no forearm term
            plain = self.backward == "none" and self.polish_iters == 0
            fit_cfg = dataclasses.replace(cfg, voxel_size=voxel_size, forearm=cfg.forearm and plain)
            pose, log_weights, info = ecm(model, points.detach(), mask, start, config=fit_cfg)
        ecm_pose = pose
        fitted = ~(info.empty | info.sparse)
        converged, iterations = info.converged, info.iterations
        constants = None
        if self.polish_iters > 0 or self.backward == "implicit":
            constants = posterior_constants(model, pose, points.detach(), mask, log_weights, fit_cfg, voxel_size)

            def objective_detached(x):
                return negative_log_posterior(
                    model, x, points.detach(), mask, start, constants, self.prior, self.prior_scale
                )

            if self.polish_iters > 0:
                with torch.no_grad():
                    polished, ok, it = newton_polish(
                        objective_detached, pose, model.lower.detach(), model.upper.detach(), self.polish_iters
                    )
                pose = torch.where(fitted[:, None], polished, pose)
                converged, iterations = converged & ok, iterations + it
        if self.backward == "implicit":

            def objective(x):
                return negative_log_posterior(model, x, points, mask, init, constants, self.prior, self.prior_scale)

            H = None
            if self.hessian == "gauss-newton":
                H = gauss_newton_hessian(model, pose, points.detach(), mask, constants)
                if self.prior is not None:
                    H = H + hessian(lambda x: self.prior_scale * self.prior.energy(x), pose)[2]
            out_pose = implicit_step(objective, pose, model.lower.detach(), model.upper.detach(), H)
            out_pose = torch.where(fitted[:, None], out_pose, model.clamp(init))
        elif self.backward == "unroll":
            out_pose, log_weights = unrolled_steps(
                model, points, mask, init, pose, log_weights, fit_cfg, voxel_size, self.unroll_steps
            )
            out_pose = torch.where(fitted[:, None], out_pose, model.clamp(init))
            iterations = iterations + self.unroll_steps * fitted.long()
        else:
            out_pose = pose
        if self.backward == "none":
            with torch.no_grad():
                keypoints = model.keypoints(out_pose)
        else:
            keypoints = model.state(out_pose, check=False).keypoints
        with torch.no_grad():
            ll = mixture_loglik(
                model, out_pose.detach(), points.detach(), mask, log_weights.detach(), outliers=cfg.outliers,
                outlier_density=cfg.density, voxel_size=voxel_size, extra_variance=cfg.extra_variance,
                forearm=info.forearm,
            ).sum(-1)  # fmt: skip
            ll = torch.where(fitted, ll, torch.zeros_like(ll))
            if out_pose is ecm_pose:  # the ECM fit as it is: its own quality
                quality = info.quality
            else:  # polished or stepped: judged where it ended
                quality = _quality(model, out_pose.detach(), points.detach(), mask, log_weights.detach(), fit_cfg)
                quality = torch.where(fitted, quality, torch.zeros_like(quality))
        return {
            "pose": out_pose,
            "keypoints": keypoints,
            "loglik": ll,
            "converged": converged & fitted,
            "quality": quality,
            "lost": fitted & (quality < LOST_QUALITY),
            "iterations": iterations,
            "log_weights": log_weights.detach(),
            "info": info,
            "constants": constants,
        }


def _quality(model: HandModel, pose, points, mask, log_weights, config: ECMConfig) -> torch.Tensor:
    """:func:`~torchhand.estimate.likelihood.pose_quality` ``(B,)`` of ``pose (B, 27)`` on ``points (B, N, 3)``,
    ``mask (B, N)`` with ``log_weights (B, K)`` and the final stage of ``config`` (its extra variance and background
    density, its ``voxel_size (B,)``), centred on the voxels as ECM computes it."""
    n = mask.sum(1)
    centre = (points * mask[..., None]).sum(1) / n.clamp(min=1)[:, None]
    pts = (points - centre[:, None]) * mask[..., None]
    shifted = torch.cat([pose[:, PALM_T] - centre, pose[:, 3:]], -1)
    olog = background_log_density(pts, mask, config.density, config.voxel_size) if config.outliers else None
    features = voxel_features(pts)
    return pose_quality(model, features, mask, shifted, log_weights, olog, config.extra_variance, config.voxel_size)
