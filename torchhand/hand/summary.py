"""A hand model in words: its parameters with their limits, its segments' sizes and its keypoints.

:func:`describe` gives the facts as a JSON-ready dict (``torchhand model --json``), :func:`format_description`
the same as the text tables ``torchhand model`` prints.
"""

from __future__ import annotations

import math

import torch

from torchhand.layout import NUM_KEYPOINTS, NUM_PARAMS, NUM_SEGMENTS, PALM_T

__all__ = ["describe", "format_description"]


def describe(model) -> dict:
    """The facts of a :class:`~torchhand.hand.model.HandModel`: ``name``, ``side``, ``parameters`` (name, lower
    and upper limit, None where unbounded), ``segments`` (name, volume in cm^3, principal standard deviations in
    mm, ascending) and ``keypoints`` (names)."""
    lower, upper = model.lower.tolist(), model.upper.tolist()
    vol = model.segment_volumes.tolist()
    sd = model.segment_covariances_local.detach().double()
    sizes = [[math.sqrt(max(v, 0.0)) for v in row] for row in torch.linalg.eigvalsh(sd).tolist()]
    return {
        "name": model.description.name,
        "side": model.side,
        "parameters": [
            {"name": n, "lower": None if math.isinf(lo) else lo, "upper": None if math.isinf(hi) else hi}
            for n, lo, hi in zip(model.param_names, lower, upper)
        ],
        "segments": [
            {"name": n, "volume_cm3": v * 1e6, "std_mm": [s * 1e3 for s in sz]}
            for n, v, sz in zip(model.segment_names, vol, sizes)
        ],
        "keypoints": list(model.keypoint_names),
    }


def format_description(info: dict) -> str:
    """:func:`describe`'s dict as text: a heading, the parameter table, the segment table, the keypoints."""
    lines = [
        f"hand {info['name']} ({info['side']}): {NUM_PARAMS} pose parameters, {NUM_SEGMENTS} segments, "
        f"{NUM_KEYPOINTS} keypoints",
        "",
        f"{'#':>2}  {'parameter':<16} {'lower':>10} {'upper':>10}  unit",
    ]
    for i, p in enumerate(info["parameters"]):
        unit = "m" if i < PALM_T.stop else "rad"
        lo = "-inf" if p["lower"] is None else f"{p['lower']:.4f}"
        hi = "inf" if p["upper"] is None else f"{p['upper']:.4f}"
        lines.append(f"{i:>2}  {p['name']:<16} {lo:>10} {hi:>10}  {unit}")
    lines += ["", f"{'#':>2}  {'segment':<16} {'volume cm3':>10}  principal std (mm)"]
    for i, s in enumerate(info["segments"]):
        lines.append(f"{i:>2}  {s['name']:<16} {s['volume_cm3']:>10.2f}  " + " ".join(f"{v:6.2f}" for v in s["std_mm"]))
    lines += ["", "keypoints: " + ", ".join(f"{i} {n}" for i, n in enumerate(info["keypoints"]))]
    return "\n".join(lines)
