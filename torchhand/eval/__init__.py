"""Evaluation: accuracy metrics, and the multi-sequence evaluation (torchrun-sharded) with its report.

- :mod:`torchhand.eval.metrics`: the metrics, pure functions on tensors (mean keypoint error, curves, angles).
- :mod:`torchhand.eval.evaluation`: the driver ``evaluate(EvalConfig(...))``: load, track in batches (sharded over
  a torchrun job by :mod:`torchhand.runtime`), score, report.
- :mod:`torchhand.eval.report`: the records, ``report.json``, ``per_sequence.csv`` and the plots.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from torchhand.lazy import lazy_exports

_LAZY = {
    "EvalConfig": "torchhand.eval.evaluation",
    "evaluate": "torchhand.eval.evaluation",
    "EvaluationError": "torchhand.eval.evaluation",
    "find_sequences": "torchhand.eval.evaluation",
    "REPORT_FORMAT": "torchhand.eval.report",
    "PAPER_SECONDS_PER_FRAME": "torchhand.eval.metrics",
    "keypoint_errors": "torchhand.eval.metrics",
    "mean_keypoint_error": "torchhand.eval.metrics",
    "joint_angle_errors": "torchhand.eval.metrics",
    "worst_keypoint_curve": "torchhand.eval.metrics",
    "failure_rate": "torchhand.eval.metrics",
    "joint_angle_summary": "torchhand.eval.metrics",
    "summarize": "torchhand.eval.metrics",
}
__getattr__, __dir__ = lazy_exports(__name__, _LAZY)

if TYPE_CHECKING:
    from torchhand.eval.evaluation import EvalConfig, EvaluationError, evaluate, find_sequences
    from torchhand.eval.metrics import (
        PAPER_SECONDS_PER_FRAME,
        failure_rate,
        joint_angle_errors,
        joint_angle_summary,
        keypoint_errors,
        mean_keypoint_error,
        summarize,
        worst_keypoint_curve,
    )
    from torchhand.eval.report import REPORT_FORMAT

__all__ = list(_LAZY)
