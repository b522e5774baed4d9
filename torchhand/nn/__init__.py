"""The learning-pipeline layer: a differentiable mixture loss and a pose refiner with a gradient contract.

:func:`mixture_nll` / :class:`MixtureLoss` (:mod:`torchhand.nn.loss`): the observed-data negative
log-likelihood of voxels under the hand, differentiable in pose, points and shape.
:class:`HandRefiner` (:mod:`torchhand.nn.refiner`): batched ECM refinement as an ``nn.Module`` whose gradient
behaviour is chosen with ``backward="none" | "implicit" | "unroll"`` (:mod:`torchhand.nn.implicit`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from torchhand.lazy import lazy_exports

_LAZY = {
    "mixture_nll": "torchhand.nn.loss",
    "mixture_loglik": "torchhand.nn.loss",
    "MixtureLoss": "torchhand.nn.loss",
    "HandRefiner": "torchhand.nn.refiner",
    "RefinerResult": "torchhand.nn.refiner",
    "refiner_config": "torchhand.nn.refiner",
    "BACKWARD_MODES": "torchhand.nn.implicit",
}
__getattr__, __dir__ = lazy_exports(__name__, _LAZY)

if TYPE_CHECKING:
    from torchhand.nn.implicit import BACKWARD_MODES
    from torchhand.nn.loss import MixtureLoss, mixture_loglik, mixture_nll
    from torchhand.nn.refiner import HandRefiner, RefinerResult, refiner_config

__all__ = list(_LAZY)
