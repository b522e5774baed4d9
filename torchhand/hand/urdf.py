"""Hand URDFs: parsing and checking the description, and the one adapter around pytorch-kinematics.

A URDF is parsed twice: by pytorch-kinematics (the chain whose forward kinematics we run) and here (the joint
axes, limits and the solid geometry of each segment, which pytorch-kinematics does not expose).
:class:`KinematicChain` is the only place that touches pytorch-kinematics: it keeps the fixed joint offsets in
float64 (pytorch-kinematics 0.10 rounds them through float32 while parsing), moves with ``.to()``, reads the
chain's topology for the plain-tensor forward kinematics (:func:`torchhand.hand.kinematics.chain_transforms`,
the default) and turns the frames-first output into the package's batch-first layout.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass

import numpy as np
import pytorch_kinematics as pk
import torch

from torchhand.errors import ModelError
from torchhand.hand.kinematics import chain_transforms
from torchhand.hand.shape import rpy_to_matrix
from torchhand.layout import JOINT_NAMES, KEYPOINT_FRAMES, NUM_SEGMENTS, SEGMENT_NAMES

__all__ = ["BACKENDS", "Primitive", "HandDescription", "KinematicChain", "parse_urdf"]


@dataclass(frozen=True)
class Primitive:
    """One solid of a segment: a cylinder (along its own z) or a box, placed in the segment's frame."""

    segment: int
    kind: str  # "cylinder" or "box"
    T_link_prim: np.ndarray  # (4, 4)
    size: tuple[float, ...]  # cylinder (radius, length); box (sx, sy, sz)

    @property
    def volume(self) -> float:
        if self.kind == "cylinder":
            r, L = self.size
            return math.pi * r * r * L
        return float(np.prod(self.size))

    def moments(self) -> tuple[np.ndarray, np.ndarray]:
        """Centroid ``(3,)`` and covariance ``(3, 3)`` of the uniformly filled solid, in the segment frame."""
        if self.kind == "cylinder":
            r, L = self.size
            local = np.diag([r * r / 4, r * r / 4, L * L / 12])
        else:
            local = np.diag(np.square(self.size) / 12.0)
        R = self.T_link_prim[:3, :3]
        return self.T_link_prim[:3, 3].copy(), R @ local @ R.T


@dataclass
class HandDescription:
    """What the hand model needs from a URDF, checked: segments, joints, keypoint frames and solids."""

    urdf: str
    name: str
    joint_names: tuple[str, ...]
    joint_child: tuple[str, ...]
    axes: np.ndarray  # (21, 3) in the child frame
    lower: np.ndarray  # (21,)
    upper: np.ndarray
    primitives: tuple[Primitive, ...]
    parent: dict[str, str]  # link -> parent link
    joint_of_link: dict[str, str]  # link -> the joint that ends in it

    def ancestors(self, link: str) -> list[str]:
        """Links from ``link`` up to (excluding) the root."""
        out = []
        while link in self.parent:
            out.append(link)
            link = self.parent[link]
        return out

    def moving_joints(self, link: str) -> set[str]:
        """Names of the revolute joints that move ``link``."""
        return {self.joint_of_link[l] for l in self.ancestors(link)} & set(self.joint_names)

    def segment_moments(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Volume ``(16,)``, centroid ``(16, 3)`` and covariance ``(16, 3, 3)`` of each segment's solids.

        The solids of one segment are assumed not to overlap; their moments combine by volume.
        """
        vol = np.zeros(NUM_SEGMENTS)
        mean = np.zeros((NUM_SEGMENTS, 3))
        second = np.zeros((NUM_SEGMENTS, 3, 3))
        for p in self.primitives:
            m, C = p.moments()
            vol[p.segment] += p.volume
            mean[p.segment] += p.volume * m
            second[p.segment] += p.volume * (C + np.outer(m, m))
        mean /= vol[:, None]
        cov = second / vol[:, None, None] - mean[:, :, None] * mean[:, None, :]
        return vol, mean, 0.5 * (cov + cov.transpose(0, 2, 1))


def _floats(text: str | None, n: int, what: str) -> np.ndarray:
    try:
        v = np.array([float(x) for x in (text or "").split()]) if text is not None else np.zeros(n)
    except ValueError as e:
        raise ModelError(f"URDF: {what} is not a list of numbers: {text!r}") from e
    if v.shape != (n,) or not np.isfinite(v).all():
        raise ModelError(f"URDF: {what} should hold {n} finite numbers, got {text!r}")
    return v


def _origin(el) -> np.ndarray:
    T = np.eye(4)
    o = el.find("origin") if el is not None else None
    if o is not None:
        T[:3, :3] = rpy_to_matrix(_floats(o.get("rpy", "0 0 0"), 3, "origin rpy"))
        T[:3, 3] = _floats(o.get("xyz", "0 0 0"), 3, "origin xyz")
    return T


def parse_urdf(text: str) -> tuple[HandDescription, KinematicChain]:
    """Check a hand URDF and load it with pytorch-kinematics.

    Raises:
        ModelError: the text is not XML, or lacks a segment link, a keypoint frame or one of the 21 joints,
            a joint is not revolute or has no limits, the palm is not the root, or a segment has no solid.
    """
    try:
        root = ET.fromstring(text)
    except ET.ParseError as e:
        raise ModelError(f"URDF is not valid XML: {e}") from e
    if root.tag != "robot":
        raise ModelError(f"URDF: expected a <robot> root element, got <{root.tag}>")
    links = {l.get("name"): l for l in root.findall("link")}
    joints = {j.get("name"): j for j in root.findall("joint")}
    missing_links = [n for n in SEGMENT_NAMES + KEYPOINT_FRAMES if n not in links]
    if missing_links:
        raise ModelError(f"URDF: missing links {missing_links}")
    missing_joints = [n for n in JOINT_NAMES if n not in joints]
    if missing_joints:
        raise ModelError(f"URDF: missing joints {missing_joints}")
    parent, joint_of_link, origin_of_link = {}, {}, {}
    for name, j in joints.items():
        p, c = j.find("parent"), j.find("child")
        if p is None or c is None:
            raise ModelError(f"URDF: joint {name!r} lacks a parent or child")
        parent[c.get("link")] = p.get("link")
        joint_of_link[c.get("link")] = name
        origin_of_link[c.get("link")] = _origin(j)
    roots = [l for l in links if l not in parent]
    if roots != ["palm"]:
        raise ModelError(f"URDF: the palm must be the only root link, got roots {roots}")
    extra = [n for n, j in joints.items() if j.get("type") != "fixed" and n not in JOINT_NAMES]
    if extra:
        raise ModelError(f"URDF: unexpected movable joints {extra}; the hand has exactly {list(JOINT_NAMES)}")
    axes, lower, upper, child = [], [], [], []
    for n in JOINT_NAMES:
        j = joints[n]
        if j.get("type") != "revolute":
            raise ModelError(f"URDF: joint {n!r} must be revolute, got {j.get('type')!r}")
        a = _floats(j.find("axis").get("xyz") if j.find("axis") is not None else "1 0 0", 3, f"{n} axis")
        if abs(np.linalg.norm(a) - 1) > 1e-6:
            raise ModelError(f"URDF: joint {n!r} axis must be a unit vector, got {a.tolist()}")
        lim = j.find("limit")
        if lim is None or lim.get("lower") is None or lim.get("upper") is None:
            raise ModelError(f"URDF: joint {n!r} needs <limit lower=... upper=...>")
        lo, hi = float(lim.get("lower")), float(lim.get("upper"))
        if not lo < hi:
            raise ModelError(f"URDF: joint {n!r} has lower limit {lo} >= upper {hi}")
        axes.append(a)
        lower.append(lo)
        upper.append(hi)
        child.append(j.find("child").get("link"))
    prims = []
    for k, seg in enumerate(SEGMENT_NAMES):
        for vis in links[seg].findall("visual"):
            g = vis.find("geometry")
            cyl = g.find("cylinder") if g is not None else None
            box = g.find("box") if g is not None else None
            if cyl is not None:
                size = (float(cyl.get("radius")), float(cyl.get("length")))
                prims.append(Primitive(k, "cylinder", _origin(vis), size))
            elif box is not None:
                prims.append(Primitive(k, "box", _origin(vis), tuple(_floats(box.get("size"), 3, "box size"))))
        if not any(p.segment == k for p in prims):
            raise ModelError(f"URDF: segment link {seg!r} has no cylinder or box geometry")
        if any(min(p.size) <= 0 for p in prims if p.segment == k):
            raise ModelError(f"URDF: segment link {seg!r} has a solid of non-positive size")
    try:
        chain = pk.build_chain_from_urdf(text)
    except Exception as e:  # pytorch-kinematics raises bare exceptions on malformed input
        raise ModelError(f"URDF could not be loaded by pytorch-kinematics: {e}") from e
    if tuple(chain.get_joint_parameter_names()) != JOINT_NAMES:
        # the chain orders joints depth-first; our pose layout fixes JOINT_NAMES order
        raise ModelError(
            f"URDF: joints must appear in the order {list(JOINT_NAMES)}, "
            f"pytorch-kinematics read {chain.get_joint_parameter_names()}"
        )
    kin = KinematicChain(chain, _float64_offsets(chain, origin_of_link), torch.as_tensor(np.stack(axes)))
    desc = HandDescription(
        urdf=text,
        name=root.get("name", "hand"),
        joint_names=JOINT_NAMES,
        joint_child=tuple(child),
        axes=np.stack(axes),
        lower=np.array(lower),
        upper=np.array(upper),
        primitives=tuple(prims),
        parent=parent,
        joint_of_link=joint_of_link,
    )
    return desc, kin


def _float64_offsets(chain: pk.Chain, origin_of_link: dict[str, np.ndarray]) -> torch.Tensor:
    """The chain's fixed joint offsets ``(F, 4, 4)`` in float64, recomputed from the URDF text.

    pytorch-kinematics 0.10 converts every ``rpy`` through float32 while parsing, so a float64 chain would
    carry rotations that are orthonormal only to ~1e-8 and analytic Jacobians would disagree with autograd at
    that level. The offsets are recomputed here and checked against the parsed ones.
    """
    offsets = torch.zeros(chain._num_frames, 4, 4, dtype=torch.float64)
    for name, i in chain.frame_to_idx.items():
        offsets[i] = torch.as_tensor(origin_of_link.get(name, np.eye(4)))
    parsed = chain._static_offsets.to(torch.float64)
    if (offsets - parsed).abs().max() > 1e-5:
        raise ModelError("URDF: link origins are not supported; put every offset on the joints")
    return offsets


#: the forward kinematics :class:`KinematicChain` runs: ``"native"``
#: (:func:`torchhand.hand.kinematics.chain_transforms`, plain tensor operations) or ``"pk"`` (pytorch-kinematics'
#: ``forward_kinematics_tensor``)
BACKENDS = ("native", "pk")


class KinematicChain:
    """A pytorch-kinematics chain with float64 joint offsets, ``.to()`` and batch-first forward kinematics.

    pytorch-kinematics parses the URDF; the chain's topology (frame names, parents, the joint of each frame,
    levels by depth) is read from it once, as plain Python tuples, and :meth:`forward` computes the frames with
    :func:`~torchhand.hand.kinematics.chain_transforms` (``backend="native"``, what :class:`HandModel` uses by
    default: it compiles with ``fullgraph=True``, goes through ``vmap``/``jacrev`` and has exact second
    derivatives) or with pytorch-kinematics' own kernel (``backend="pk"``, this adapter's default, whose analytic
    backward supports no double backward). Both give bit-identical transforms.

    Args:
        chain: the parsed ``pytorch_kinematics.Chain``.
        offsets: ``(F, 4, 4)`` float64 fixed offsets of its frames (:func:`parse_urdf` computes them).
        axes: ``(21, 3)`` joint axes (the URDF's, in float64); default: the chain's.
    """

    def __init__(self, chain: pk.Chain, offsets: torch.Tensor, axes: torch.Tensor | None = None):
        self.pk_chain = chain
        F = chain._num_frames
        #: frame names in output order
        self.frame_names: tuple[str, ...] = tuple(chain.idx_to_frame[i] for i in range(F))
        #: per frame the index of its parent frame (-1 for the root)
        self.parent: tuple[int, ...] = tuple(int(i) for i in chain._direct_parent_idx.tolist())
        kinds = chain.joint_type_indices.tolist()
        if any(k not in (0, 1) for k in kinds):
            raise ModelError("URDF: only revolute and fixed joints are supported")
        #: per frame whether a revolute joint moves it, and that joint's index (0 for fixed frames)
        self.revolute: tuple[bool, ...] = tuple(k == 1 for k in kinds)
        self.frame_joint: tuple[int, ...] = tuple(int(i) for i in chain._joint_indices_clamped.tolist())
        #: frame indices by depth, the root first
        self.levels: tuple[tuple[int, ...], ...] = tuple(tuple(int(i) for i in l.tolist()) for l in chain._bfs_levels)
        self._offsets = offsets.to(torch.float64)
        self._axes = (chain.axes if axes is None else axes).detach().to("cpu", torch.float64)
        self._sync_offsets()

    def _sync_offsets(self) -> None:
        # re-derived from the float64 copy on every move, so float32 -> float64 keeps no float32 rounding
        device, dtype = self.pk_chain.device, self.pk_chain.dtype
        self.pk_chain._static_offsets = self._offsets.to(device, dtype)
        self.offsets = self.pk_chain._static_offsets
        self.axes = self._axes.to(device, dtype)
        self.pk_chain.axes = self.axes
        self.is_revolute = torch.tensor(self.revolute, device=device)

    def set_offsets(self, offsets: torch.Tensor, axes: torch.Tensor | None = None) -> None:
        """Replace the fixed offsets ``(F, 4, 4)`` and the joint axes ``(21, 3)`` (kept in float64, used by both
        backends)."""
        if tuple(offsets.shape) != tuple(self._offsets.shape):
            raise ModelError(f"chain offsets: expected shape {tuple(self._offsets.shape)}, got {tuple(offsets.shape)}")
        self._offsets = offsets.detach().to("cpu", torch.float64)
        if axes is not None:
            if tuple(axes.shape) != tuple(self._axes.shape):
                raise ModelError(f"chain axes: expected shape {tuple(self._axes.shape)}, got {tuple(axes.shape)}")
            self._axes = axes.detach().to("cpu", torch.float64)
        self._sync_offsets()

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> KinematicChain:
        """Move the chain (in place, like ``pytorch_kinematics.Chain.to``) and return it."""
        self.pk_chain = self.pk_chain.to(dtype=dtype, device=device)
        self._sync_offsets()
        return self

    @property
    def dtype(self) -> torch.dtype:
        return self.pk_chain.dtype

    @property
    def device(self) -> torch.device:
        return torch.device(self.pk_chain.device)

    @property
    def num_frames(self) -> int:
        return len(self.frame_names)

    def frame_index(self, name: str) -> int:
        """Index of frame ``name`` in the output of :meth:`forward`."""
        return self.pk_chain.frame_to_idx[name]

    def forward(
        self,
        theta: torch.Tensor,
        analytical_grad: bool = True,
        backend: str = "pk",
        offsets: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Transforms ``T_palm_frame (B, F, 4, 4)`` of every frame for joint angles ``theta (B, 21)``.

        Args:
            theta: ``(B, 21)`` in the chain's dtype and on its device.
            analytical_grad: ``backend="pk"`` only: pytorch-kinematics' analytic backward (``False``: autograd
                through its forward). The native kernel always differentiates by plain autograd.
            backend: ``"pk"`` or ``"native"`` (:data:`BACKENDS`; the model passes its own).
            offsets: ``(F, 4, 4)`` fixed offsets to use instead of the chain's (``"native"`` only: a hand whose
                shape is a learnable parameter passes offsets that carry gradients).

        Both backends compute frames first, ``(F, B, 4, 4)``; this is the one place that converts to batch first.
        """
        if backend == "native":
            T = chain_transforms(
                theta,
                self.axes,
                self.offsets if offsets is None else offsets,
                self.is_revolute,
                self.frame_joint,
                self.parent,
                self.levels,
            )
        elif backend == "pk":
            if offsets is not None:
                raise ModelError("KinematicChain.forward: offsets= needs backend='native'")
            T = self.pk_chain.forward_kinematics_tensor(theta, analytical_grad=analytical_grad)
        else:
            raise ModelError(f"KinematicChain.forward: backend must be one of {BACKENDS}, got {backend!r}")
        return T.transpose(0, 1)
