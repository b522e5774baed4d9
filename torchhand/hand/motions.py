"""Pose sequences for simulation and evaluation: the paper's finger wave, smooth random motion, named poses.

Every function returns poses ``(T, 27)`` (``T`` frames, the layout of :data:`torchhand.layout.PARAM_NAMES`) in
the model's dtype and on its device, with every joint angle inside the model's limits (``model.clamp``).
Values are built on the CPU in float64 and moved once, so a sequence is the same on every device up to the
rounding of the model's dtype.

* :func:`wave`: the sequence of the paper's section 5, each digit in turn (thumb first) flexing and extending
  while the others rest; :func:`wave_moving_digit` says which digit moves in each frame.
* :func:`random_motion`: seeded, smooth motion of every joint within its limits and of the palm around a base
  placement, with a bounded change per frame.
* :func:`named_pose` / :func:`static`: ``"open"``, ``"fist"``, ``"pinch"``, ``"point"``, once or repeated.
* :func:`from_array`: a user-supplied ``(T, 27)`` array checked, converted and clamped into the limits.

Joint index tables (indices into the 27-vector, ``NUM_PALM +`` the index in :data:`torchhand.layout.JOINT_NAMES`):
:data:`DIGIT_JOINTS`, :data:`FLEXION_JOINTS` and :data:`ABDUCTION_JOINTS`, each keyed by digit name
(:data:`torchhand.hand.shape.DIGITS`: thumb, index, middle, ring, little). They are plain lists, to index tensors
with (``pose[:, FLEXION_JOINTS["index"]]``); treat them as read-only.
"""

from __future__ import annotations

import math
import operator

import numpy as np
import torch

from torchhand import so3
from torchhand.errors import DeviceError, DTypeError, ShapeError, TorchhandError, check_finite, check_tensor
from torchhand.layout import DIGITS, JOINT_NAMES, JOINTS, NUM_PALM, NUM_PARAMS, PALM, PALM_R, PALM_T

__all__ = [
    "DIGIT_JOINTS",
    "FLEXION_JOINTS",
    "ABDUCTION_JOINTS",
    "NAMED_POSES",
    "wave",
    "wave_moving_digit",
    "random_motion",
    "named_pose",
    "static",
    "fist_closing",
    "from_array",
    "MOTIONS",
    "MIN_FRAMES",
    "motion",
]

_FLEXION_SUFFIXES = ("_flex", "_pip", "_dip", "_ip")

#: Digit name -> indices into the 27-vector of all its joints.
DIGIT_JOINTS: dict[str, list[int]] = {
    d: [NUM_PALM + i for i, n in enumerate(JOINT_NAMES) if n.startswith(d + "_")] for d in DIGITS
}
#: Digit name -> indices of its flexion joints: thumb CMC flex, MCP flex, IP; finger MCP flex, PIP, DIP.
FLEXION_JOINTS: dict[str, list[int]] = {
    d: [j for j in DIGIT_JOINTS[d] if JOINT_NAMES[j - NUM_PALM].endswith(_FLEXION_SUFFIXES)] for d in DIGITS
}
#: Digit name -> indices of its abduction joints: thumb CMC and MCP abduction; finger MCP abduction.
ABDUCTION_JOINTS: dict[str, list[int]] = {d: [j for j in DIGIT_JOINTS[d] if j not in FLEXION_JOINTS[d]] for d in DIGITS}

#: Names accepted by :func:`named_pose` and :func:`static`.
NAMED_POSES = ("open", "fist", "pinch", "point")

# Wave: the flexion of each digit at the top of its bend, as fractions of the joint's upper limit (times the
# amplitude). A finger's DIP follows its PIP (2/3 of the PIP angle), as in a natural curl.
_WAVE_FRACTIONS = {
    "thumb_cmc_flex": 0.6,
    "thumb_mcp_flex": 0.7,
    "thumb_ip": 0.7,
    "mcp_flex": 0.8,
    "pip": 0.8,
}
_DIP_PER_PIP = 2.0 / 3.0

# Named poses: joint angles (radians) by joint name; unnamed joints are 0. Tuned on the default hand with
# model.keypoints: the pinch brings the thumb tip to about 1.2 cm of the index tip, the fist and the point lay
# the thumb across the middle phalanges of the curled fingers. Positive abduction turns a finger towards the
# thumb on either hand, so the open spread is the same for a left and a right hand.
_CURLED = {"mcp_flex": 1.45, "pip": 1.7, "dip": 1.1}
_THUMB_OVER = {"thumb_cmc_abd": 0.42, "thumb_cmc_flex": 0.42, "thumb_mcp_abd": 0.15, "thumb_mcp_flex": 0.62,
               "thumb_ip": 1.07}  # fmt: skip


def _finger(name: str, angles: dict[str, float]) -> dict[str, float]:
    return {f"{name}_{j}": v for j, v in angles.items()}


_NAMED_ANGLES: dict[str, dict[str, float]] = {
    "open": {"index_mcp_abd": 0.12, "ring_mcp_abd": -0.1, "little_mcp_abd": -0.2},
    "fist": {**_THUMB_OVER, **{k: v for f in DIGITS[1:] for k, v in _finger(f, _CURLED).items()}},
    "pinch": {
        "thumb_cmc_abd": 0.3,
        "thumb_cmc_flex": 0.52,
        "thumb_mcp_flex": 0.3,
        "thumb_ip": 0.3,
        **_finger("index", {"mcp_flex": 0.7, "pip": 0.78, "dip": 0.5}),
        **_finger("middle", {"mcp_flex": 0.25, "pip": 0.3, "dip": 0.2}),
        **_finger("ring", {"mcp_flex": 0.3, "pip": 0.35, "dip": 0.25}),
        **_finger("little", {"mcp_flex": 0.35, "pip": 0.4, "dip": 0.3}),
    },
    "point": {**_THUMB_OVER, **{k: v for f in DIGITS[2:] for k, v in _finger(f, _CURLED).items()}},
}


# ---------------------------------------------------------------------------------------------- helpers
def _frames(frames, minimum: int = 1) -> int:
    if isinstance(frames, bool):
        raise TorchhandError(f"frames: expected an integer >= {minimum}, got {frames!r}")
    try:
        n = operator.index(frames)
    except TypeError:
        raise TorchhandError(f"frames: expected an integer >= {minimum}, got {frames!r}") from None
    if n < minimum:
        raise TorchhandError(f"frames: expected an integer >= {minimum}, got {n}")
    return n


def _number(x, name: str, minimum: float | None = None, positive: bool = False) -> float:
    try:
        v = float(x)
    except (TypeError, ValueError):
        raise TorchhandError(f"{name}: expected a number, got {x!r}") from None
    bad = not math.isfinite(v) or (minimum is not None and v < minimum) or (positive and v <= 0)
    if bad:
        need = "a positive number" if positive else "a finite number" + ("" if minimum is None else f" >= {minimum}")
        raise TorchhandError(f"{name}: expected {need}, got {v}")
    return v


def _as_tensor(x, name: str) -> torch.Tensor:
    """A tensor of ``x`` (tensor, numpy array or nested sequence) keeping its dtype; non-numbers raise."""
    if isinstance(x, torch.Tensor):
        return x
    try:
        arr = np.asarray(x)
        return torch.as_tensor(arr)
    except (TypeError, ValueError, RuntimeError) as e:
        raise DTypeError(f"{name}: expected a floating-point array, got {type(x).__name__} ({e})") from None


def _palm(palm) -> torch.Tensor:
    """The palm placement ``(6,)`` as float64 on the CPU (``None``: the origin, unrotated)."""
    if palm is None:
        return torch.zeros(NUM_PALM, dtype=torch.float64)
    p = _as_tensor(palm, "palm")
    check_tensor(p, "6", "palm")
    return p.detach().to("cpu", torch.float64)


def _finish(model, poses: torch.Tensor) -> torch.Tensor:
    """float64 CPU poses ``(T, 27)`` -> the model's dtype and device, joints clamped into the limits."""
    return model.clamp(poses.to(device=model.device, dtype=model.dtype))


def _limits64(model) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    lower = model.lower.detach().to("cpu", torch.float64)
    upper = model.upper.detach().to("cpu", torch.float64)
    rest = model.rest_pose().detach().to("cpu", torch.float64)
    return lower, upper, rest


# ---------------------------------------------------------------------------------------------- wave
def wave_moving_digit(frames: int = 50, device: torch.device | str | None = None) -> torch.Tensor:
    """The digit that moves in each frame of :func:`wave`: ``(T,)`` long, 0 thumb, 1 index, ..., 4 little.

    Frame ``t`` belongs to digit ``floor(5 t / T)``: five consecutive windows of ``T / 5`` frames each
    (``T = 50``: frames 0-9 the thumb, 10-19 the index, ...). ``T`` must be at least 5.
    """
    T = _frames(frames, len(DIGITS))
    t = torch.arange(T, dtype=torch.long, device=device)
    return torch.div(t * len(DIGITS), T, rounding_mode="floor")


def _wave_phase(T: int) -> torch.Tensor:
    """Position ``(T,)`` in ``(0, 1)`` of each frame inside its digit's window (frame centres)."""
    t = torch.arange(T, dtype=torch.float64)
    u = (t + 0.5) * len(DIGITS) / T
    return u - torch.floor(u)


def _wave_targets(model, amplitude: float) -> torch.Tensor:
    """The pose ``(5, 27)`` of each digit at the top of its bend (float64, CPU, within the limits)."""
    lower, upper, rest = _limits64(model)
    targets = rest.repeat(len(DIGITS), 1)
    for i, d in enumerate(DIGITS):
        for j in FLEXION_JOINTS[d]:
            name = JOINT_NAMES[j - 6]
            if name.endswith("_dip"):
                pip = NUM_PALM + JOINT_NAMES.index(f"{d}_pip")
                targets[i, j] = _DIP_PER_PIP * amplitude * _WAVE_FRACTIONS["pip"] * upper[pip]
            else:
                key = name if name in _WAVE_FRACTIONS else name.split("_", 1)[1]
                targets[i, j] = amplitude * _WAVE_FRACTIONS[key] * upper[j]
    return torch.minimum(torch.maximum(targets, lower), upper)


def wave(model, frames: int = 50, palm=None, amplitude: float = 0.8) -> torch.Tensor:
    """The paper's wave (section 5): each digit in turn, thumb first, bends and straightens while the rest wait.

    The ``T`` frames are cut into five windows of ``T / 5`` frames (:func:`wave_moving_digit`). In its window
    a digit's flexion joints (:data:`FLEXION_JOINTS`) follow a raised cosine ``s = sin^2(pi u)``, ``u`` the
    frame's position in ``(0, 1)`` inside the window, from the rest pose to a bend and back:
    ``rest + s (target - rest)``. The bend is ``amplitude`` times a natural fraction of each joint's upper
    limit: fingers MCP 0.8, PIP 0.8 and the DIP 2/3 of the PIP angle; thumb CMC 0.6, MCP 0.7, IP 0.7. Every
    frame of a window has ``s > 0``, so exactly one digit is off its rest pose in every frame; abduction
    joints and the other digits stay at ``model.rest_pose()``.

    Args:
        model: the :class:`~torchhand.hand.model.HandModel` (its limits, dtype and device).
        frames: ``T >= 5``; the paper's sequence has 50.
        palm: ``(6,)`` palm centre (metres) and axis-angle orientation, fixed over the sequence;
            default the origin, unrotated.
        amplitude: ``>= 0``, scales the bend; angles beyond a limit are clamped onto it.

    Returns:
        poses ``(T, 27)`` in the model's dtype and device.
    """
    T = _frames(frames, len(DIGITS))
    amplitude = _number(amplitude, "amplitude", minimum=0.0)
    base = _palm(palm)
    _, _, rest = _limits64(model)
    targets = _wave_targets(model, amplitude)
    digit = wave_moving_digit(T)
    s = torch.sin(math.pi * _wave_phase(T)) ** 2  # (T,)
    poses = rest + s[:, None] * (targets[digit] - rest)
    poses[:, PALM] = base
    return _finish(model, poses)


# ---------------------------------------------------------------------------------------------- random
def random_motion(
    model,
    frames: int,
    generator: torch.Generator | None = None,
    seed: int | None = None,
    smoothness: float = 50.0,
    palm_translation: float = 0.02,
    palm_rotation: float = 0.3,
    palm=None,
    margin: float = 0.05,
) -> torch.Tensor:
    """Smooth random motion of every joint within its limits, and of the palm around a base placement.

    Each of the 27 channels is ``f(t) = sum_k a_k sin(2 pi w_k t + phi_k)`` over ``k = 1..3`` with random
    weights ``a_k`` (summing to 1, so ``|f| <= 1``), frequencies ``w_k`` uniform in
    ``[0.5, 1] / smoothness`` cycles per frame and phases uniform in ``[0, 2 pi)``. A joint is
    ``mid + half f(t)`` with ``mid`` the centre of its range and ``half`` half its range less ``margin``, so
    it stays ``margin`` inside its limits. The palm centre is ``palm[:3] + palm_translation f(t)`` (per axis,
    metres) and its orientation ``log(exp(palm[3:6]) exp(palm_rotation f(t)))`` (a local rotation, each
    axis-angle component within ``palm_rotation`` radians).

    Because ``|d/dt sin| <= 1``, a joint changes by at most ``2 pi half / smoothness`` per frame: 0.136 rad
    for the widest joint (finger MCP flexion) with the defaults. All random numbers are drawn on the CPU in
    float64: the motion depends only on the seed (or the generator's state), never on the model's device.

    Args:
        model: the :class:`~torchhand.hand.model.HandModel` (its limits, dtype and device).
        frames: ``T >= 1``.
        generator: a CPU ``torch.Generator`` to draw from; or
        seed: an integer seed for a fresh generator. With neither, torch's global generator is used.
        smoothness: ``> 0``, the shortest period of the motion in frames.
        palm_translation: ``>= 0``, amplitude of the palm translation per axis (metres).
        palm_rotation: ``>= 0``, amplitude of each component of the palm's local rotation (radians).
        palm: ``(6,)`` base palm placement; default the origin, unrotated.
        margin: ``>= 0``, distance (radians) kept from each joint limit.

    Returns:
        poses ``(T, 27)`` in the model's dtype and device.
    """
    T = _frames(frames)
    smoothness = _number(smoothness, "smoothness", positive=True)
    palm_translation = _number(palm_translation, "palm_translation", minimum=0.0)
    palm_rotation = _number(palm_rotation, "palm_rotation", minimum=0.0)
    margin = _number(margin, "margin", minimum=0.0)
    if generator is not None and seed is not None:
        raise TorchhandError("random_motion: pass either a generator or a seed, not both")
    if seed is not None:
        generator = torch.Generator().manual_seed(operator.index(seed))
    if generator is not None and generator.device.type != "cpu":
        raise DeviceError(f"generator: expected a CPU torch.Generator, got one on {generator.device}")
    base = _palm(palm)
    lower, upper, _ = _limits64(model)

    K = 3
    u = torch.rand(NUM_PARAMS, K, 3, generator=generator, dtype=torch.float64)
    weights = 0.25 + u[..., 0]
    weights = weights / weights.sum(-1, keepdim=True)  # (27, K)
    freqs = (0.5 + 0.5 * u[..., 1]) / smoothness  # cycles per frame
    phases = 2.0 * math.pi * u[..., 2]
    t = torch.arange(T, dtype=torch.float64)[:, None, None]
    f = (weights * torch.sin(2.0 * math.pi * freqs * t + phases)).sum(-1)  # (T, 27) in [-1, 1]

    lo, hi = lower[JOINTS], upper[JOINTS]
    mid = 0.5 * (lo + hi)
    half = (0.5 * (hi - lo) - margin).clamp(min=0.0)
    poses = torch.empty(T, NUM_PARAMS, dtype=torch.float64)
    poses[:, JOINTS] = mid + half * f[:, JOINTS]
    poses[:, PALM_T] = base[PALM_T] + palm_translation * f[:, PALM_T]
    R = so3.exp(base[PALM_R]) @ so3.exp(palm_rotation * f[:, PALM_R])
    poses[:, PALM_R] = so3.log(R)
    return _finish(model, poses)


# ---------------------------------------------------------------------------------------------- named
def named_pose(model, name: str, palm=None) -> torch.Tensor:
    """A named hand pose ``(27,)``; ``name`` one of :data:`NAMED_POSES`.

    * ``"open"``: fingers straight and slightly spread (index towards the thumb, ring and little away).
    * ``"fist"``: every finger curled near its limits, the thumb folded across the curled middle phalanges.
    * ``"pinch"``: thumb tip and index tip brought together (about 1.2 cm apart on the default hand, the
      fingertip keypoints sit on the bone axes), the other fingers relaxed.
    * ``"point"``: the index straight, the other fingers and the thumb as in the fist.

    Args:
        model: the :class:`~torchhand.hand.model.HandModel`.
        name: the pose's name.
        palm: ``(6,)`` palm placement; default the origin, unrotated.

    Returns:
        pose ``(27,)`` in the model's dtype and device, clamped into the joint limits.
    """
    if name not in _NAMED_ANGLES:
        raise TorchhandError(f"named pose: expected one of {NAMED_POSES}, got {name!r}")
    _, _, pose = _limits64(model)
    for joint, angle in _NAMED_ANGLES[name].items():
        pose[NUM_PALM + JOINT_NAMES.index(joint)] = angle
    pose[PALM] = _palm(palm)
    return _finish(model, pose)


def static(model, name: str, frames: int, palm=None) -> torch.Tensor:
    """The named pose :func:`named_pose` repeated over ``frames`` frames: ``(T, 27)``."""
    T = _frames(frames)
    return named_pose(model, name, palm).expand(T, NUM_PARAMS).clone()


def fist_closing(model, frames: int = 12, closing: int = 8, palm=None) -> torch.Tensor:
    """A fast fist: the ``"open"`` hand closes into the ``"fist"`` (:func:`named_pose`) in ``closing`` frames, then
    holds it for the rest.

    Frame ``t < closing`` is ``open + s (fist - open)`` with the raised cosine ``s = (1 - cos(pi t / (closing -
    1))) / 2`` (``s = 1`` from frame ``closing - 1`` on; the largest step, mid-way, moves the finger joints about
    0.4 rad for the default 8 frames). Curled fingers are the visual hull's worst case: the space between the
    fingers and the palm is carved as solid (:mod:`torchhand.estimate.hull`).

    Args:
        model: the :class:`~torchhand.hand.model.HandModel`.
        frames: ``T >= 2``. closing: frames of the closing, ``2 <= closing <= T``.
        palm: ``(6,)`` palm placement, fixed; default the origin, unrotated.

    Returns:
        poses ``(T, 27)`` in the model's dtype and device.
    """
    T = _frames(frames, 2)
    n = _frames(closing, 2)
    if n > T:
        raise TorchhandError(f"closing: expected at most frames={T} frames, got {n}")
    a = named_pose(model, "open", palm).detach().to("cpu", torch.float64)
    b = named_pose(model, "fist", palm).detach().to("cpu", torch.float64)
    u = (torch.arange(T, dtype=torch.float64) / (n - 1)).clamp(max=1.0)
    s = 0.5 - 0.5 * torch.cos(math.pi * u)
    return _finish(model, a + s[:, None] * (b - a))


# ---------------------------------------------------------------------------------------------- arrays
def from_array(model, poses) -> torch.Tensor:
    """A user-supplied pose sequence checked and converted: ``(T, 27)`` in the model's dtype and device.

    ``poses`` may be a tensor, a numpy array or a nested sequence of floats of shape ``(T, 27)``, ``T >= 1``,
    floating point and finite. Joint angles outside the model's limits are clamped onto them (silently: the
    result is always a valid pose sequence; compare with the input to find what moved). The palm columns
    ``0..5`` are kept as they are. The input is never modified.

    Raises:
        ShapeError: not two-dimensional with 27 columns, or no frame.
        DTypeError: not floating point (integers, booleans, complex numbers, strings, objects).
        NonFiniteError: NaN or infinite values, also ones that overflow the model's dtype.
    """
    x = _as_tensor(poses, "poses")
    check_tensor(x, "T 27", "poses")
    if x.shape[0] == 0:
        raise ShapeError("poses: expected at least one frame, got shape (0, 27)")
    x = x.detach().to(device=model.device, dtype=model.dtype)
    check_finite(x, f"poses (as {model.dtype})")
    return model.clamp(x)


# ---------------------------------------------------------------------------------------------- by name
#: the motions by name, as ``torchhand simulate --motion`` offers them: the wave, a random motion, the fast
#: fist, and each of :data:`NAMED_POSES` held still
MOTIONS = ("wave", "random", "fist-closing", *NAMED_POSES)
#: the fewest frames a motion of :data:`MOTIONS` takes (1 where not listed)
MIN_FRAMES = {"wave": 5}


def motion(model, name: str, frames: int, seed: int = 0) -> torch.Tensor:
    """The motion ``name`` (one of :data:`MOTIONS`) over ``frames`` frames: ``(T, 27)``.

    ``"wave"`` is :func:`wave` (at least 5 frames), ``"random"`` :func:`random_motion` seeded by ``seed``,
    ``"fist-closing"`` :func:`fist_closing` closing in two thirds of the frames, and a name of
    :data:`NAMED_POSES` that pose held (:func:`static`).
    """
    if name not in MOTIONS:
        raise TorchhandError(f"motion: expected one of {', '.join(MOTIONS)}, got {name!r}")
    least = MIN_FRAMES.get(name, 1)
    if isinstance(frames, int) and not isinstance(frames, bool) and frames < least:
        raise TorchhandError(f"frames: the {name} motion needs at least {least} frame(s), got {frames}")
    if name == "wave":
        return wave(model, frames)
    if name == "random":
        return random_motion(model, frames, seed=seed)
    if name == "fist-closing":
        return fist_closing(model, frames, max(2, round(2 * frames / 3)))
    return static(model, name, frames)
