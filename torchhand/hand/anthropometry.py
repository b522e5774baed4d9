"""Random hands: :class:`~torchhand.hand.shape.HandShape` samples drawn from published adult anthropometry.

Sources (the numbers are in ``shared/hand_dimensions.md``; mm, mean +- SD):

- Hand length (wrist crease to middle fingertip) and hand breadth at the metacarpals, by sex: ANSUR II, C. C.
  Gordon et al., *2012 Anthropometric Survey of U.S. Army Personnel: Methods and Summary Statistics*,
  NATICK/TR-15/007 (2014): men 193.3 +- 9.9 and 88.3 +- 4.4, women 181.1 +- 10.1 and 78.2 +- 3.8.
- Bone proportions: A. Buryanov, V. Kotiuk, "Proportions of hand segments", *Int. J. Morphol.* 28(3):755-758
  (2010), Table I (66 adult right hands): each bone's coefficient of variation (SD / mean).
- Finger breadth: index finger breadth at the PIP joint, 5th / 50th / 95th percentile men 19 / 21 / 23 mm, women
  16 / 18 / 21 mm (FAA *Human Factors Design Standard*, appendix B; approximate).

How a sample is made (every step batched, float64):

1. Sex: given, or male / female with probability 1/2 each.
2. Hand length ``L`` and breadth ``B`` from the sex's normal distributions (standard scores clamped to +-4), with
   an assumed correlation ``rho_length_breadth`` (0.6; the sources give marginals only).
3. Proportions: each of the 15 digit segments and the palm's length (wrist line to knuckles, the middle
   metacarpal) get a log-normal factor whose spread is the bone's residual variation in Buryanov & Kotiuk, i.e.
   its coefficient of variation with the overall size variation removed: ``sqrt(cv_bone^2 - cv_size^2)``, where
   ``cv_size`` is the pooled (both sexes) coefficient of variation of ANSUR II hand length (6.3%); the factors
   are independent (an assumption).
4. The proportioned default hand is scaled uniformly so that its :attr:`~HandShape.hand_length` is ``L``, then
   its knuckles' (and thumb base's) ``x`` positions and the palm radius are scaled so that its
   :attr:`~HandShape.palm_width` is ``B``.
5. Radii: the default's segment radii scaled together so that the index finger's breadth at the PIP (twice the
   proximal segment's radius) follows the sex's percentiles (normal, SD from the 5th-95th spread), correlated
   with the hand breadth (``rho_breadth_finger``, 0.6, assumed).

Each hand uses one row of 20 uniform draws, so the first ``k`` hands of ``n`` drawn from one generator state are
the ``k`` drawn from it (prefix-stable). The topology and the thumb's orientation are the default hand's, so
every sample is a valid URDF and :class:`~torchhand.hand.model.HandModel` (``side="left"`` mirrors it).
Lengths in metres.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from torchhand.errors import ModelError, TorchhandError
from torchhand.hand.shape import HandShape

__all__ = ["ANTHROPOMETRY", "sample_shape_vectors", "sample_shapes"]

#: ANSUR II (hand length, hand breadth) and FAA (index PIP breadth) by sex: (mean, SD) in metres.
ANTHROPOMETRY = {
    "male": {
        "hand_length": (0.1933, 0.0099),
        "hand_breadth": (0.0883, 0.0044),
        "index_pip_breadth": (0.021, (0.023 - 0.019) / (2 * 1.6449)),
    },
    "female": {
        "hand_length": (0.1811, 0.0101),
        "hand_breadth": (0.0782, 0.0038),
        # 5th / 50th / 95th = 16 / 18 / 21 mm: the mean of a normal through the 5th and 95th, SD from their spread
        "index_pip_breadth": (0.0185, (0.021 - 0.016) / (2 * 1.6449)),
    },
}

# Buryanov & Kotiuk 2010, Table I: (mean, SD) mm of the segments each HandShape length stands for.
# Thumb: metacarpal, proximal, distal (+ soft tissue); fingers: proximal, middle, distal (+ soft tissue).
_BONES_MM = (
    ((46.22, 3.94), (31.57, 3.13), (21.67 + 5.67, math.hypot(1.60, 0.61))),
    ((39.78, 4.94), (22.38, 2.51), (15.82 + 3.84, math.hypot(2.26, 0.59))),
    ((44.63, 3.81), (26.33, 3.00), (17.40 + 3.95, math.hypot(1.85, 0.61))),
    ((41.37, 3.87), (25.65, 3.29), (17.30 + 3.95, math.hypot(2.22, 0.60))),
    ((32.74, 2.77), (18.11, 2.54), (15.96 + 3.73, math.hypot(2.45, 0.62))),
)
_MIDDLE_METACARPAL_MM = (64.60, 5.38)


def _pooled_length_cv() -> float:
    m, f = ANTHROPOMETRY["male"]["hand_length"], ANTHROPOMETRY["female"]["hand_length"]
    mean = (m[0] + f[0]) / 2
    var = (m[1] ** 2 + f[1] ** 2) / 2 + ((m[0] - f[0]) / 2) ** 2
    return math.sqrt(var) / mean


_CV_SIZE = _pooled_length_cv()


def _residual_cv(mean: float, sd: float) -> float:
    return math.sqrt(max((sd / mean) ** 2 - _CV_SIZE**2, 0.0))


_SEGMENT_CV = torch.tensor([[_residual_cv(*b) for b in digit] for digit in _BONES_MM], dtype=torch.float64)
_PALM_CV = _residual_cv(*_MIDDLE_METACARPAL_MM)
_Z_CLAMP = 4.0
_SEXES = ("female", "male")


def _check_sex(sex) -> str | None:
    if sex is not None and sex not in _SEXES:
        raise ModelError(f"sex: expected None, 'female' or 'male', got {sex!r}")
    return sex


def sample_shape_vectors(
    n: int,
    generator: torch.Generator | None = None,
    sex: str | None = None,
    base: HandShape | None = None,
    rho_length_breadth: float = 0.6,
    rho_breadth_finger: float = 0.6,
    proportion_spread: float = 1.0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``n`` random adult right hands as shape vectors (see the module docstring for the method and sources).

    Args:
        n: number of hands ``B``.
        generator: a seeded CPU ``torch.Generator`` for reproducible draws.
        sex: ``None`` (each hand male or female with probability 1/2), ``"female"`` or ``"male"``.
        base: the hand whose topology, proportions and thumb orientation are varied (default ``HandShape()``).
        rho_length_breadth, rho_breadth_finger: assumed correlations (hand length with breadth, hand breadth
            with finger breadth).
        proportion_spread: multiplies the proportion factors' spread (0: every hand is a scaled ``base`` with
            its palm widened or narrowed).

    Returns:
        vectors: ``(B, 52)`` float64, :meth:`HandShape.vector_names` order (build a shape with
        :meth:`HandShape.from_vector`). male: ``(B,)`` bool.
    """
    if int(n) != n or n < 0:
        raise TorchhandError(f"n: expected an int >= 0, got {n!r}")
    n = int(n)
    _check_sex(sex)
    for label, rho in (("rho_length_breadth", rho_length_breadth), ("rho_breadth_finger", rho_breadth_finger)):
        if not -1.0 <= rho <= 1.0:
            raise TorchhandError(f"{label}: expected in [-1, 1], got {rho!r}")
    if not (math.isfinite(proportion_spread) and proportion_spread >= 0):
        raise TorchhandError(f"proportion_spread: expected a finite number >= 0, got {proportion_spread!r}")
    base = HandShape() if base is None else base
    f64 = torch.float64

    # one row of 20 uniform numbers per hand (sex, then 19 standard scores by the inverse normal CDF): the draws
    # are prefix-stable, the first k hands of a draw of n are the draw of k from the same generator state
    u = torch.rand(n, 20, generator=generator, dtype=f64)
    u_sex = u[:, 0]
    z_all = torch.special.ndtri(u[:, 1:]).clamp(-_Z_CLAMP, _Z_CLAMP)
    z = z_all[:, :3]  # length, breadth, finger breadth (independent standard scores)
    z_seg = z_all[:, 3:18].reshape(n, 5, 3)
    z_palm = z_all[:, 18]
    male = (u_sex < 0.5) if sex is None else torch.full((n,), sex == "male")

    def by_sex(key: str) -> tuple[torch.Tensor, torch.Tensor]:
        m, f = ANTHROPOMETRY["male"][key], ANTHROPOMETRY["female"][key]
        mean = torch.where(male, torch.tensor(m[0], dtype=f64), torch.tensor(f[0], dtype=f64))
        sd = torch.where(male, torch.tensor(m[1], dtype=f64), torch.tensor(f[1], dtype=f64))
        return mean, sd

    z_len = z[:, 0]
    z_br = rho_length_breadth * z_len + math.sqrt(1 - rho_length_breadth**2) * z[:, 1]
    z_fi = rho_breadth_finger * z_br + math.sqrt(1 - rho_breadth_finger**2) * z[:, 2]
    mean, sd = by_sex("hand_length")
    L = mean + sd * z_len
    mean, sd = by_sex("hand_breadth")
    B = mean + sd * z_br
    mean, sd = by_sex("index_pip_breadth")
    W = mean + sd * z_fi

    v0 = base.to_vector().expand(n, -1)
    lengths = v0[:, 0:15].reshape(n, 5, 3) * torch.exp(proportion_spread * _SEGMENT_CV * z_seg)
    bases = v0[:, 30:45].reshape(n, 5, 3).clone()
    wrist = v0[:, 48:51].clone()
    palm_factor = torch.exp(proportion_spread * _PALM_CV * z_palm)
    bases[:, :, 1] = bases[:, :, 1] * palm_factor[:, None]
    wrist[:, 1] = wrist[:, 1] * palm_factor
    # uniform scale to the hand length
    length_now = bases[:, 2, 1] - wrist[:, 1] + lengths[:, 2].sum(-1)
    s = L / length_now
    lengths = lengths * s[:, None, None]
    bases = bases * s[:, None, None]
    wrist = wrist * s[:, None]
    palm_radius = v0[:, 51] * s
    # breadth: knuckles' x and the palm radius
    width_now = (bases[:, 4, 0] - bases[:, 1, 0]).abs() + 2 * palm_radius
    b = B / width_now
    bases[:, :, 0] = bases[:, :, 0] * b[:, None]
    palm_radius = palm_radius * b
    # radii: index PIP breadth
    radii = v0[:, 15:30].reshape(n, 5, 3) * (W / (2 * base.radii[1][0]))[:, None, None]
    out = torch.cat(
        [lengths.reshape(n, 15), radii.reshape(n, 15), bases.reshape(n, 15), v0[:, 45:48], wrist, palm_radius[:, None]],
        -1,
    )
    return out, male


def sample_shapes(
    n: int,
    generator: torch.Generator | None = None,
    sex: str | None = None,
    base: HandShape | None = None,
    names: Sequence[str] | None = None,
    **kwargs,
) -> list[HandShape]:
    """``n`` random adult right hands as :class:`HandShape` objects (``sample_shape_vectors`` made into shapes).

    Each is named ``names[i]`` or ``"sampled_<i>_<sex>"``; further keyword arguments go to
    :func:`sample_shape_vectors`. A left hand: ``HandModel.from_shape(shape, side="left")``.
    """
    vectors, male = sample_shape_vectors(n, generator=generator, sex=sex, base=base, **kwargs)
    if names is not None and len(names) != len(vectors):
        raise TorchhandError(f"names: expected {len(vectors)} names, got {len(names)}")
    out = []
    for i, (v, m) in enumerate(zip(vectors, male.tolist(), strict=True)):
        name = names[i] if names is not None else f"sampled_{i}_{'male' if m else 'female'}"
        out.append(HandShape.from_vector(v, name=name))
    return out
