"""Evaluation: accuracy metrics and the multi-sequence evaluation (torchrun-sharded) with its report."""
