"""HandShape: the measured dimensions of a hand, and the URDF built from them.

Conventions (metres, radians). The palm frame has its origin at the palm centre (midway between the wrist and
the middle of the middle and ring knuckles), ``y`` pointing distally along the fingers, ``z`` out of the back of
the hand (dorsal), and ``x = y x z``: towards the little finger for a right hand, towards the index finger for a
left hand. Every finger segment has its frame at its proximal joint with ``y`` along the bone and ``z`` dorsal;
a straight finger at the zero pose points along the palm's ``y``.

A :class:`HandShape` always describes a right hand; ``to_urdf(side="left")`` mirrors it through the palm's
``y-z`` plane.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from dataclasses import dataclass, field

import numpy as np

from torchhand.atomic import atomic_write_text
from torchhand.errors import ModelError, NonFiniteError, ShapeError
from torchhand.layout import DIGITS, KEYPOINT_NAMES, NUM_KEYPOINTS, PHALANGES

__all__ = ["HandShape", "SHAPE_VECTOR_SIZE", "joint_limits_deg", "rpy_to_matrix", "shape_geometry"]

_DEG = math.pi / 180.0
# Joint limits in degrees (see assets/README.md for the sources).
_LIMITS_DEG = {
    "thumb_cmc_abd": (-10.0, 50.0),
    "thumb_cmc_flex": (-10.0, 50.0),
    "thumb_mcp_abd": (-15.0, 15.0),
    "thumb_mcp_flex": (-10.0, 60.0),
    "thumb_ip": (-10.0, 80.0),
    "mcp_abd": (-20.0, 20.0),
    "middle_mcp_abd": (-15.0, 15.0),
    "mcp_flex": (-25.0, 90.0),
    "pip": (0.0, 105.0),
    "dip": (0.0, 85.0),
}


def joint_limits_deg(name: str) -> tuple[float, float]:
    """Anatomical range ``(lower, upper)`` in degrees of the joint ``name``."""
    if name in _LIMITS_DEG:
        return _LIMITS_DEG[name]
    return _LIMITS_DEG[name.split("_", 1)[1]]


Vec3 = tuple[float, float, float]


def _vector_names() -> tuple[str, ...]:
    digits = [f"{d}_{kind}_{i}" for kind in ("length", "radius") for d in DIGITS for i in range(3)]
    bases = [f"{d}_base_{a}" for d in DIGITS for a in "xyz"]
    return (
        *digits,
        *bases,
        "thumb_roll",
        "thumb_pitch",
        "thumb_yaw",
        "wrist_x",
        "wrist_y",
        "wrist_z",
        "palm_radius",
    )


_VECTOR_NAMES = _vector_names()
#: length of :meth:`HandShape.to_vector` (52)
SHAPE_VECTOR_SIZE = len(_VECTOR_NAMES)


def _vec(v) -> Vec3:
    return tuple(float(x) for x in v)  # type: ignore[return-value]


def rpy_to_matrix(rpy) -> np.ndarray:
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def _matrix_to_rpy(R: np.ndarray) -> Vec3:
    # URDF convention R = Rz(yaw) Ry(pitch) Rx(roll)
    pitch = math.asin(-max(-1.0, min(1.0, R[2, 0])))
    if abs(math.cos(pitch)) > 1e-9:
        roll = math.atan2(R[2, 1], R[2, 2])
        yaw = math.atan2(R[1, 0], R[0, 0])
    else:  # gimbal lock: put everything in yaw
        roll = 0.0
        yaw = math.atan2(-R[0, 1], R[1, 1])
    return (roll, pitch, yaw)


@dataclass(frozen=True)
class HandShape:
    """Dimensions of a right hand (metres); the default is a 50th-percentile adult.

    Attributes:
        lengths: per digit (thumb, index, middle, ring, little) the three segment lengths from joint centre to
            joint centre (the distal one to the fingertip). Thumb: metacarpal (CMC to MCP), proximal phalanx
            (MCP to IP), distal phalanx (IP to tip). Fingers: proximal, middle, distal phalanges.
        radii: per digit the radii of the three segment cylinders.
        bases: per digit the position in the palm frame of its first joint: the thumb's CMC, the fingers' MCP.
        thumb_rpy: orientation (URDF roll-pitch-yaw) of the thumb's zero-pose frame in the palm frame.
        wrist: the wrist keypoint in the palm frame.
        palm_radius: radius of the four palm cylinders laid along the metacarpals (wrist line to each MCP).
        name: a label carried into the URDF.
    """

    lengths: tuple[Vec3, ...] = (
        (0.0470, 0.0330, 0.0270),
        (0.0420, 0.0245, 0.0205),
        (0.0465, 0.0285, 0.0215),
        (0.0435, 0.0275, 0.0212),
        (0.0350, 0.0200, 0.0197),
    )
    radii: tuple[Vec3, ...] = (
        (0.0120, 0.0105, 0.0095),
        (0.0100, 0.0090, 0.0080),
        (0.0102, 0.0092, 0.0082),
        (0.0097, 0.0087, 0.0077),
        (0.0088, 0.0078, 0.0070),
    )
    bases: tuple[Vec3, ...] = (
        (-0.0240, -0.0280, -0.0100),
        (-0.0315, 0.0450, 0.0),
        (-0.0105, 0.0460, 0.0),
        (0.0105, 0.0460, 0.0),
        (0.0315, 0.0400, 0.0),
    )
    thumb_rpy: Vec3 = (0.0, -60.0 * _DEG, 40.0 * _DEG)
    wrist: Vec3 = (0.0, -0.0460, 0.0)
    palm_radius: float = 0.0102
    name: str = field(default="default")

    def __post_init__(self) -> None:
        for label, table in (("lengths", self.lengths), ("radii", self.radii), ("bases", self.bases)):
            arr = np.asarray(table, dtype=float)
            if arr.shape != (5, 3):
                raise ShapeError(f"HandShape.{label}: expected 5 digits x 3 values, got shape {arr.shape}")
            if not np.isfinite(arr).all():
                raise ModelError(f"HandShape.{label}: expected finite values, got {arr.tolist()}")
            object.__setattr__(self, label, tuple(_vec(r) for r in arr))
        for label in ("lengths", "radii"):
            if (np.asarray(getattr(self, label)) <= 0).any():
                raise ModelError(f"HandShape.{label}: expected positive sizes, got {getattr(self, label)}")
        for label in ("thumb_rpy", "wrist"):
            arr = np.asarray(getattr(self, label), dtype=float)
            if arr.shape != (3,) or not np.isfinite(arr).all():
                raise ModelError(f"HandShape.{label}: expected 3 finite numbers, got {getattr(self, label)}")
            object.__setattr__(self, label, _vec(arr))
        if not (math.isfinite(self.palm_radius) and self.palm_radius > 0):
            raise ModelError(f"HandShape.palm_radius: expected a positive number, got {self.palm_radius}")

    # ------------------------------------------------------------------ derived sizes
    @property
    def palm_width(self) -> float:
        """Breadth across the index and little metacarpals, cylinder surfaces included."""
        return abs(self.bases[4][0] - self.bases[1][0]) + 2 * self.palm_radius

    @property
    def hand_length(self) -> float:
        """Wrist keypoint to the middle fingertip at the zero pose."""
        return self.bases[2][1] - self.wrist[1] + sum(self.lengths[2])

    def scaled(self, s: float, name: str | None = None) -> HandShape:
        """The same hand uniformly scaled by ``s``, named ``name`` (default ``"<name>_x<s>"``, e.g.
        ``"default_x0.85"``: a scaled hand never keeps the name of the one it came from)."""
        if not (math.isfinite(s) and s > 0):
            raise ModelError(f"HandShape.scaled: expected a positive scale, got {s}")
        if name is None:
            name = f"{self.name}_x{s:g}"

        def mul(t):
            return tuple(tuple(s * x for x in row) for row in t)

        return dataclasses.replace(
            self,
            lengths=mul(self.lengths),
            radii=mul(self.radii),
            bases=mul(self.bases),
            wrist=tuple(s * x for x in self.wrist),
            palm_radius=s * self.palm_radius,
            name=name,
        )

    def same_shape(self, other: HandShape) -> bool:
        """Whether ``other`` has the same dimensions (every field but the ``name``, exactly): a hand's identity is
        its values, so a renamed hand is the same hand and a rescaled one is not."""
        return isinstance(other, HandShape) and dataclasses.replace(other, name=self.name) == self

    # ------------------------------------------------------------------ flat vector
    @staticmethod
    def vector_names() -> tuple[str, ...]:
        """Names of the 52 entries of :meth:`to_vector`, in order (metres and radians):

        ``<digit>_length_<i>`` (15: thumb, index, middle, ring, little; segment ``i = 0, 1, 2`` from proximal to
        distal), ``<digit>_radius_<i>`` (15, same order), ``<digit>_base_<x|y|z>`` (15), ``thumb_roll
        thumb_pitch thumb_yaw`` (3), ``wrist_x wrist_y wrist_z`` (3), ``palm_radius`` (1).
        """
        return _VECTOR_NAMES

    def to_vector(self, dtype=None, device=None):
        """The shape as a flat tensor ``(52,)`` in :meth:`vector_names` order (default ``torch.float64``).

        The vector always describes the right hand (a :class:`HandShape` is one): a left hand is its mirror image
        and has the same vector, so the side is carried beside the vector (a flag in labels), never in it. In
        float64 the round trip ``HandShape.from_vector(s.to_vector(), name=s.name) == s`` is exact; float32 rounds.
        """
        import torch

        values = [x for table in (self.lengths, self.radii, self.bases) for row in table for x in row]
        values += [*self.thumb_rpy, *self.wrist, self.palm_radius]
        return torch.tensor(values, dtype=torch.float64).to(device=device, dtype=dtype or torch.float64)

    @classmethod
    def from_vector(cls, v, side: str = "right", name: str = "from_vector") -> HandShape:
        """The shape of a flat vector ``(52,)`` (tensor, array or sequence; :meth:`vector_names` order).

        Args:
            v: the vector, as :meth:`to_vector` writes it (any float dtype; read as float64).
            side: ``"right"`` or ``"left"``: which hand the vector was taken from. Checked only: the vector of a
                left hand is that of its right mirror image (see :meth:`to_vector`), so the result is the same
                right-hand shape; build the left hand with ``HandModel.from_shape(shape, side="left")``.
            name: the returned shape's name.

        Raises:
            ShapeError: not 52 values. NonFiniteError: NaN or inf. ModelError: a non-positive length or radius,
            or a bad ``side``.
        """
        if side not in ("right", "left"):
            raise ModelError(f"HandShape.from_vector: side must be 'right' or 'left', got {side!r}")
        if hasattr(v, "detach"):
            v = v.detach().cpu().double().numpy()
        try:
            a = np.asarray(v, dtype=np.float64)
        except (TypeError, ValueError) as e:
            raise ShapeError(f"HandShape.from_vector: expected {SHAPE_VECTOR_SIZE} numbers, got {v!r} ({e})") from None
        if a.shape != (SHAPE_VECTOR_SIZE,):
            raise ShapeError(f"HandShape.from_vector: expected shape ({SHAPE_VECTOR_SIZE},), got {a.shape}")
        if not np.isfinite(a).all():
            bad = [_VECTOR_NAMES[i] for i in np.flatnonzero(~np.isfinite(a))]
            raise NonFiniteError(f"HandShape.from_vector: expected finite values, got NaN or inf at {bad}")
        sizes = a[:30]
        if (sizes <= 0).any() or a[51] <= 0:
            bad = [_VECTOR_NAMES[i] for i in [*np.flatnonzero(sizes <= 0), *([51] if a[51] <= 0 else [])]]
            raise ModelError(f"HandShape.from_vector: expected positive lengths and radii, got <= 0 at {bad}")
        t = a[:45].reshape(3, 5, 3)
        return cls(
            lengths=tuple(_vec(r) for r in t[0]),
            radii=tuple(_vec(r) for r in t[1]),
            bases=tuple(_vec(r) for r in t[2]),
            thumb_rpy=_vec(a[45:48]),
            wrist=_vec(a[48:51]),
            palm_radius=float(a[51]),
            name=name,
        )

    # ------------------------------------------------------------------ JSON
    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["format"] = "torchhand.shape"
        d["version"] = 1
        return d

    @classmethod
    def from_dict(cls, d: dict) -> HandShape:
        if not isinstance(d, dict) or d.get("format") != "torchhand.shape":
            raise ModelError("hand shape: expected a JSON object with format 'torchhand.shape'")
        names = {f.name for f in dataclasses.fields(cls)}
        missing = names - set(d) - {"name"}
        if missing:
            raise ModelError(f"hand shape: missing fields {sorted(missing)}")
        try:
            return cls(**{k: d[k] for k in names if k in d})
        except (TypeError, ValueError) as e:
            if isinstance(e, ModelError | ShapeError):
                raise
            raise ModelError(f"hand shape: invalid values ({e})") from e

    def save(self, path: str | os.PathLike) -> None:
        """Write the shape as JSON, atomically (temporary file, then rename)."""
        atomic_write_text(path, json.dumps(self.to_dict(), indent=2))

    @classmethod
    def load(cls, path: str | os.PathLike) -> HandShape:
        """Read a shape written by :meth:`save`; raises :class:`ModelError` on an unreadable file."""
        try:
            with open(path) as f:
                d = json.load(f)
        except (OSError, json.JSONDecodeError, UnicodeDecodeError) as e:
            raise ModelError(f"hand shape file {str(path)!r} cannot be read: {e}") from e
        try:
            return cls.from_dict(d)
        except (ModelError, ShapeError) as e:
            raise type(e)(f"hand shape file {str(path)!r}: {e}") from None

    # ------------------------------------------------------------------ from a skeleton
    @classmethod
    def from_keypoints(cls, keypoints, radii=None, side: str = "right", name: str = "measured") -> HandShape:
        """Build a shape from 21 measured keypoints of one hand (any rigid placement, fingers roughly straight).

        Args:
            keypoints: ``(21, 3)`` array or tensor in metres, in :data:`KEYPOINT_NAMES` order.
            radii: optional ``(5, 3)`` segment radii; by default the default shape's radii scaled by the ratio
                of each digit's measured length to its default length.
            side: ``"right"`` or ``"left"``: which hand the keypoints are of.

        Segment lengths, finger bases, the wrist and the thumb direction come from the skeleton; the thumb's
        roll about its own axis, which straight-finger keypoints do not determine, is the default's.
        """
        k = np.asarray(keypoints.detach().cpu() if hasattr(keypoints, "detach") else keypoints, dtype=float)
        if k.shape != (NUM_KEYPOINTS, 3):
            raise ShapeError(f"HandShape.from_keypoints: expected keypoints of shape (21, 3), got {k.shape}")
        if not np.isfinite(k).all():
            raise ModelError("HandShape.from_keypoints: keypoints hold NaN or inf")
        if side not in ("right", "left"):
            raise ModelError(f"HandShape.from_keypoints: side must be 'right' or 'left', got {side!r}")
        if side == "left":  # mirror into a right hand, then proceed
            k = k * np.array([-1.0, 1.0, 1.0])
        kp = {n: i for i, n in enumerate(KEYPOINT_NAMES)}
        index_mcp, little_mcp = kp["index_mcp"], kp["little_mcp"]
        wrist, knuckle_mid = k[kp["wrist"]], 0.5 * (k[kp["middle_mcp"]] + k[kp["ring_mcp"]])
        y = knuckle_mid - wrist
        if np.linalg.norm(y) < 1e-6:
            raise ModelError("HandShape.from_keypoints: the wrist coincides with the knuckles")
        y /= np.linalg.norm(y)
        x = k[little_mcp] - k[index_mcp]
        x -= y * (x @ y)
        if np.linalg.norm(x) < 1e-6:
            raise ModelError("HandShape.from_keypoints: index and little knuckles coincide along the palm axis")
        x /= np.linalg.norm(x)
        z = np.cross(x, y)
        R = np.stack([x, y, z], axis=1)  # palm frame axes as columns, in the input frame
        origin = 0.5 * (wrist + knuckle_mid)
        q = (k - origin) @ R  # keypoints in the palm frame
        chains = [[kp[n] for n in KEYPOINT_NAMES if n.startswith(d + "_")] for d in DIGITS]  # base to tip
        lengths = [[float(np.linalg.norm(q[c[i + 1]] - q[c[i]])) for i in range(3)] for c in chains]
        default = cls()
        if radii is None:
            radii = [[r * sum(lengths[d]) / sum(default.lengths[d]) for r in default.radii[d]] for d in range(5)]
        # the thumb's zero-pose frame: rotate the default's so that its y axis points from CMC to MCP
        R0 = rpy_to_matrix(default.thumb_rpy)
        d = q[2] - q[1]
        d /= np.linalg.norm(d)
        R_thumb = _rotation_between(R0[:, 1], d) @ R0
        palm_scale = np.linalg.norm(q[little_mcp] - q[index_mcp]) / np.linalg.norm(
            np.subtract(default.bases[4], default.bases[1])
        )
        return cls(
            lengths=tuple(_vec(r) for r in lengths),
            radii=tuple(_vec(r) for r in radii),
            bases=tuple(_vec(q[c[0]]) for c in chains),
            thumb_rpy=_matrix_to_rpy(R_thumb),
            wrist=_vec(q[0]),
            palm_radius=default.palm_radius * float(palm_scale),
            name=name,
        )

    # ------------------------------------------------------------------ URDF
    def to_urdf(self, side: str = "right") -> str:
        """URDF text of this hand: 16 segment links with cylinder geometry, 21 revolute joints, keypoint frames."""
        if side not in ("right", "left"):
            raise ModelError(f"HandShape.to_urdf: side must be 'right' or 'left', got {side!r}")
        return _UrdfWriter(self, mirror=side == "left").write()


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vector ``a`` to unit vector ``b``."""
    v = np.cross(a, b)
    c = float(a @ b)
    if c < -1 + 1e-12:  # opposite: any perpendicular axis
        axis = np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 1.0, 0])
        axis /= np.linalg.norm(axis)
        return 2 * np.outer(axis, axis) - np.eye(3)
    K = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + K + K @ K / (1 + c)


_CYL_ALONG_Y = (-math.pi / 2, 0.0, 0.0)  # URDF cylinders run along z; this turns z onto the segment's y


def _rpy_matrix_torch(rpy):
    """:func:`rpy_to_matrix` on a tensor ``(3,)`` (differentiable): ``Rz(yaw) Ry(pitch) Rx(roll)``."""
    import torch

    c, s = torch.cos(rpy), torch.sin(rpy)
    o, one = torch.zeros_like(rpy[0]), torch.ones_like(rpy[0])

    def mat(*rows):
        return torch.stack([torch.stack(r) for r in rows])

    Rx = mat((one, o, o), (o, c[0], -s[0]), (o, s[0], c[0]))
    Ry = mat((c[1], o, s[1]), (o, one, o), (-s[1], o, c[1]))
    Rz = mat((c[2], -s[2], o), (s[2], c[2], o), (o, o, one))
    return Rz @ Ry @ Rx


def shape_geometry(vector, side: str = "right"):
    """The URDF's geometry as differentiable tensors of a shape vector ``(52,)`` (:meth:`HandShape.to_vector`).

    The same hand :meth:`HandShape.to_urdf` writes, link for link, without the rounding of the URDF text (about
    1e-6 relative): keep the two in step when the URDF changes (``tests/test_shape.py`` compares them).

    Returns:
        ``(offsets, cylinders)``: ``offsets`` maps each child link to the ``(4, 4)`` origin of the joint that
        ends in it, in its parent's frame; ``cylinders`` lists ``(segment link, centre (3,), R (3, 3), radius (),
        length ())`` in the link's frame (the cylinder runs along ``R``'s z axis), per segment in
        :data:`~torchhand.layout.SEGMENT_NAMES` order and in each link in the URDF's order. Dtype and device
        follow ``vector``.
    """
    import torch

    if side not in ("right", "left"):
        raise ModelError(f"shape_geometry: side must be 'right' or 'left', got {side!r}")
    v = vector
    L = v[:15].reshape(5, 3)
    r = v[15:30].reshape(5, 3)
    bases = v[30:45].reshape(5, 3)
    rpy, wrist, palm_radius = v[45:48], v[48:51], v[51]
    # constants made on the vector's device (a tensor from a Python list would be a host-to-device copy)
    o = torch.zeros_like(v[0])
    eye = torch.eye(3, dtype=v.dtype, device=v.device)
    e0, e1, e2 = eye.unbind(0)
    M = torch.stack([-e0, e1, e2]) if side == "left" else eye
    cyl_R = M @ torch.stack([e0, e2, -e1]) @ M  # Rx(-pi/2), exactly
    bottom = torch.cat([torch.zeros_like(v[:3]), torch.ones_like(v[:1])])[None]

    def origin(xyz, R=None):
        R = eye if R is None else M @ R @ M
        return torch.cat([torch.cat([R, (M @ xyz)[:, None]], 1), bottom], 0)

    def along_y(y):
        return torch.stack([o, y, o])

    offsets = {"wrist": origin(wrist)}
    cylinders = []
    for b in bases[1:]:
        length = b[1] - wrist[1]
        cylinders.append(("palm", M @ torch.stack([b[0], wrist[1] + length / 2, b[2]]), cyl_R, palm_radius, length))
    for d, digit in enumerate(DIGITS):
        seg = [f"{digit}_{p}" for p in PHALANGES]
        if digit == "thumb":
            offsets["thumb_cmc"] = origin(bases[0], _rpy_matrix_torch(rpy))
            offsets[seg[0]] = origin(along_y(o))
            offsets["thumb_mcp"] = origin(along_y(L[d, 0]))
            offsets[seg[1]] = origin(along_y(o))
        else:
            offsets[f"{digit}_knuckle"] = origin(bases[d])
            offsets[seg[0]] = origin(along_y(o))
            offsets[seg[1]] = origin(along_y(L[d, 0]))
        offsets[seg[2]] = origin(along_y(L[d, 1]))
        offsets[f"{digit}_tip"] = origin(along_y(L[d, 2]))
        for i in range(3):
            cylinders.append((seg[i], M @ along_y(L[d, i] / 2), cyl_R, r[d, i], L[d, i]))
    order = {name: k for k, name in enumerate(("palm",) + tuple(f"{d}_{p}" for d in DIGITS for p in PHALANGES))}
    cylinders.sort(key=lambda c: order[c[0]])  # stable: palm first, then each digit's segments
    return offsets, cylinders


class _UrdfWriter:
    def __init__(self, shape: HandShape, mirror: bool):
        self.s = shape
        self.M = np.diag([-1.0, 1.0, 1.0]) if mirror else np.eye(3)
        self.lines: list[str] = []

    # mirroring: positions x -> M x, rotations R -> M R M, joint axes a -> -M a (so angles keep their sense)
    def _xyz(self, p) -> str:
        return " ".join(f"{v:.6g}" for v in self.M @ np.asarray(p, dtype=float) + 0.0)

    def _rpy(self, rpy) -> str:
        R = self.M @ rpy_to_matrix(rpy) @ self.M
        return " ".join(f"{v:.9g}" for v in _matrix_to_rpy(R))

    def _axis(self, a) -> str:
        a = np.asarray(a, dtype=float)
        if not np.array_equal(self.M, np.eye(3)):
            a = -self.M @ a
        return " ".join(f"{v:.6g}" for v in a + 0.0)

    def link(self, name: str, cylinders=()) -> None:
        if not cylinders:
            self.lines.append(f'  <link name="{name}"/>')
            return
        self.lines.append(f'  <link name="{name}">')
        for xyz, rpy, radius, length in cylinders:
            self.lines += [
                "    <visual>",
                f'      <origin xyz="{self._xyz(xyz)}" rpy="{self._rpy(rpy)}"/>',
                f'      <geometry><cylinder radius="{radius:.6g}" length="{length:.6g}"/></geometry>',
                "    </visual>",
            ]
        self.lines.append("  </link>")

    def joint(self, name, parent, child, xyz=(0, 0, 0), rpy=(0, 0, 0), axis=None) -> None:
        kind = "fixed" if axis is None else "revolute"
        self.lines.append(f'  <joint name="{name}" type="{kind}">')
        self.lines.append(f'    <parent link="{parent}"/>\n    <child link="{child}"/>')
        self.lines.append(f'    <origin xyz="{self._xyz(xyz)}" rpy="{self._rpy(rpy)}"/>')
        if axis is not None:
            lo, hi = joint_limits_deg(name)
            self.lines.append(f'    <axis xyz="{self._axis(axis)}"/>')
            self.lines.append(f'    <limit lower="{lo * _DEG:.9g}" upper="{hi * _DEG:.9g}" effort="1" velocity="10"/>')
        self.lines.append("  </joint>")

    def segment(self, name, length, radius) -> None:
        self.link(name, [((0.0, length / 2, 0.0), _CYL_ALONG_Y, radius, length)])

    def write(self) -> str:
        s = self.s
        side = "left" if not np.array_equal(self.M, np.eye(3)) else "right"
        self.lines = [
            '<?xml version="1.0"?>',
            "<!-- Generated by torchhand from a HandShape (scripts/make_hand_urdf.py); do not edit by hand. -->",
            f'<robot name="torchhand_{side}_{s.name}">',
        ]
        palm = []
        for b in s.bases[1:]:
            length = b[1] - s.wrist[1]
            palm.append(((b[0], s.wrist[1] + length / 2, b[2]), _CYL_ALONG_Y, s.palm_radius, length))
        self.link("palm", palm)
        self.link("wrist")
        self.joint("wrist_joint", "palm", "wrist", xyz=s.wrist)
        x_axis, z_axis = (-1.0, 0.0, 0.0), (0.0, 0.0, 1.0)  # flexion turns y towards -z (palmar)
        for d, digit in enumerate(DIGITS):
            L, r = s.lengths[d], s.radii[d]
            seg = [f"{digit}_{p}" for p in PHALANGES]
            if digit == "thumb":
                self.link("thumb_cmc")
                self.joint("thumb_cmc_abd", "palm", "thumb_cmc", xyz=s.bases[0], rpy=s.thumb_rpy, axis=z_axis)
                self.segment(seg[0], L[0], r[0])
                self.joint("thumb_cmc_flex", "thumb_cmc", seg[0], axis=x_axis)
                self.link("thumb_mcp")
                self.joint("thumb_mcp_abd", seg[0], "thumb_mcp", xyz=(0, L[0], 0), axis=z_axis)
                self.segment(seg[1], L[1], r[1])
                self.joint("thumb_mcp_flex", "thumb_mcp", seg[1], axis=x_axis)
                self.segment(seg[2], L[2], r[2])
                self.joint("thumb_ip", seg[1], seg[2], xyz=(0, L[1], 0), axis=x_axis)
            else:
                self.link(f"{digit}_knuckle")
                self.joint(f"{digit}_mcp_abd", "palm", f"{digit}_knuckle", xyz=s.bases[d], axis=z_axis)
                self.segment(seg[0], L[0], r[0])
                self.joint(f"{digit}_mcp_flex", f"{digit}_knuckle", seg[0], axis=x_axis)
                self.segment(seg[1], L[1], r[1])
                self.joint(f"{digit}_pip", seg[0], seg[1], xyz=(0, L[0], 0), axis=x_axis)
                self.segment(seg[2], L[2], r[2])
                self.joint(f"{digit}_dip", seg[1], seg[2], xyz=(0, L[1], 0), axis=x_axis)
            self.link(f"{digit}_tip")
            self.joint(f"{digit}_tip_joint", seg[2], f"{digit}_tip", xyz=(0, L[2], 0))
        self.lines.append("</robot>")
        return "\n".join(self.lines) + "\n"
