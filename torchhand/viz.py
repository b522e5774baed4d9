"""Tracking quantities logged to a rerun recording (the optional extra ``torchhand[view]``).

- :func:`log_frame`: one frame's voxels (coloured by segment or responsibility), ellipsoids, keypoints and
  fit numbers; :func:`log_result`: a whole result, frame by frame; :func:`log_segment_annotations`: the segment
  names and colours.

rerun is imported inside these functions only (:func:`import_rerun`), so this module imports without it; it is
for training loops, notebooks and ``torchhand view`` (:mod:`torchhand.view`). The PNG figures are
:mod:`torchhand.eval.plots`'s. Positions are logged in metres.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np
import torch

from torchhand.errors import ShapeError, TorchhandError, check_shape
from torchhand.eval.plots import as_numpy, segment_colour
from torchhand.layout import NUM_KEYPOINTS, NUM_PARAMS, NUM_SEGMENTS, SEGMENT_NAMES

__all__ = [
    "SKELETON",
    "ViewUnavailable",
    "import_rerun",
    "log_segment_annotations",
    "ellipsoid_axes",
    "log_frame",
    "log_result",
]

#: the hand's 20 bones as keypoint index pairs ``(parent, child)``: the wrist to each digit's first keypoint, then
#: along each digit (keypoints in :data:`torchhand.layout.KEYPOINT_NAMES` order: wrist, then 4 per digit)
SKELETON = tuple(
    pair
    for first in range(1, NUM_KEYPOINTS, 4)
    for pair in zip((0, first, first + 1, first + 2), (first, first + 1, first + 2, first + 3))
)

_RERUN_HINT = "pip install 'torchhand[view]' (rerun-sdk)"


class ViewUnavailable(TorchhandError):
    """The optional extra ``torchhand[view]`` (rerun-sdk) is not installed."""


def import_rerun():
    """The ``rerun`` module, or :class:`ViewUnavailable` with the install command when it is missing."""
    try:
        import rerun
    except ImportError:
        raise ViewUnavailable(f"rerun is not installed: {_RERUN_HINT}") from None
    return rerun


def _segment_palette() -> np.ndarray:
    """``(K + 1, 3)`` uint8 colours: the 16 segments (tab20, as in :func:`plot_ellipsoids`), then grey outliers."""
    rgb = [segment_colour(k)[:3] for k in range(NUM_SEGMENTS)] + [(0.6, 0.6, 0.6)]
    return (np.asarray(rgb) * 255).round().astype(np.uint8)


def log_segment_annotations(recording=None, entity: str = "world") -> None:
    """Log (static) the segment names and colours as an annotation context at ``entity``: voxel ``class_ids``
    (segment labels) and the ellipsoids of every entity below it are then named and coloured per segment."""
    rr = import_rerun()
    palette = _segment_palette()
    info = [(k, SEGMENT_NAMES[k], tuple(int(c) for c in palette[k])) for k in range(NUM_SEGMENTS)]
    info.append((NUM_SEGMENTS, "outlier", tuple(int(c) for c in palette[NUM_SEGMENTS])))
    rr.log(entity, rr.AnnotationContext(info), static=True, recording=recording)


def _quaternions_xyzw(R: np.ndarray) -> np.ndarray:
    """Unit quaternions ``(..., 4)`` as ``(x, y, z, w)`` of rotation matrices ``(..., 3, 3)``."""
    m = R
    w = np.sqrt(np.clip(1.0 + m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2], 0.0, None)) / 2
    x = np.sqrt(np.clip(1.0 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2], 0.0, None)) / 2
    y = np.sqrt(np.clip(1.0 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2], 0.0, None)) / 2
    z = np.sqrt(np.clip(1.0 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2], 0.0, None)) / 2
    x = np.copysign(x, m[..., 2, 1] - m[..., 1, 2])
    y = np.copysign(y, m[..., 0, 2] - m[..., 2, 0])
    z = np.copysign(z, m[..., 1, 0] - m[..., 0, 1])
    q = np.stack([x, y, z, w], -1)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def ellipsoid_axes(covariances, sigma: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """Half sizes ``(..., 3)`` (``sigma`` standard deviations along the principal axes) and orientations as
    quaternions ``(..., 4)`` ``(x, y, z, w)`` of Gaussians with covariances ``(..., 3, 3)``: the ellipsoid with
    these half sizes, rotated by the quaternion, is the Gaussian's ``sigma`` surface."""
    cov = as_numpy(covariances, "covariances")
    check_shape(cov, "... 3 3", "covariances")
    lam, U = np.linalg.eigh(0.5 * (cov + np.swapaxes(cov, -1, -2)))
    U = U.copy()
    U[..., :, 2] *= np.sign(np.linalg.det(U))[..., None]  # a rotation: det +1
    return sigma * np.sqrt(np.clip(lam, 0.0, None)), _quaternions_xyzw(U)


def log_frame(
    frame: int,
    points=None,
    mask=None,
    *,
    labels=None,
    responsibilities=None,
    means=None,
    covariances=None,
    keypoints=None,
    true_keypoints=None,
    loglik=None,
    quality=None,
    lost=None,
    name: str = "estimate",
    truth: bool = True,
    sigma: float = 2.0,
    recording=None,
    timeline: str = "frame",
) -> None:
    """Log one frame of a fit to the active rerun recording (or ``recording``), at ``timeline = frame``.

    Every argument but ``frame`` is optional; what is given is logged (positions in metres):

    - ``points (N, 3)`` with ``mask (N,)`` -> ``world/{name}/voxels``: coloured by ``labels (N,)`` (segment 0-15,
      -1 unlabelled; as class ids of the segment annotations, :func:`log_segment_annotations`) or else by
      ``responsibilities (N, K)`` (K = 16, or 17 with the outlier last: each voxel the responsibility-weighted mix
      of the segment colours), else grey.
    - ``means (16, 3)`` and ``covariances (16, 3, 3)`` -> ``world/{name}/gaussians``: each segment's Gaussian
      as its ``sigma`` ellipsoid.
    - ``keypoints (21, 3)`` -> ``world/{name}/skeleton`` (the bones of :data:`SKELETON`) and
      ``world/{name}/keypoints``.
    - ``true_keypoints (21, 3)`` -> ``world/truth/skeleton`` (when ``truth``), and with ``keypoints`` the mean
      keypoint error in mm -> ``metrics/keypoint_error_mm/{name}``.
    - ``loglik`` (a number) -> ``metrics/loglik/{name}``.
    - ``quality`` (a number, the fit's quality in ``[0, 1]``; a negative one, not recorded, is not logged) ->
      ``metrics/quality/{name}``; ``lost`` (bool) -> ``metrics/lost/{name}``, 1 for a frame whose fit is lost
      and 0 otherwise (see :class:`~torchhand.estimate.TrackResult`).

    Raises:
        ViewUnavailable: rerun is not installed.
        ShapeError: an argument of the wrong shape (nothing of the frame is logged then).
    """
    rr = import_rerun()
    if not isinstance(name, str) or not name or "/" in name:
        raise TorchhandError(f"name: expected a non-empty entity name without '/', got {name!r}")
    sizes: dict[str, int] = {}
    logs: list[tuple[str, object]] = []
    palette = _segment_palette()
    if points is not None:
        p = as_numpy(points, "points").astype(np.float32)
        check_shape(p, "N 3", "points", sizes=sizes)
        keep = np.ones(len(p), dtype=bool) if mask is None else as_numpy(mask, "mask").astype(bool)
        check_shape(keep, "N", "mask", sizes=sizes)
        kwargs = {}
        if labels is not None:
            lab = as_numpy(labels, "labels").astype(np.int64)
            check_shape(lab, "N", "labels", sizes=sizes)
            lab = lab[keep]
            kwargs["class_ids"] = np.where(lab < 0, NUM_SEGMENTS, lab).astype(np.uint16)
        elif responsibilities is not None:
            r = as_numpy(responsibilities, "responsibilities")
            check_shape(r, "N K", "responsibilities", sizes=sizes)
            if sizes["K"] not in (NUM_SEGMENTS, NUM_SEGMENTS + 1):
                raise ShapeError(
                    f"responsibilities: expected K = {NUM_SEGMENTS} or {NUM_SEGMENTS + 1} components, got {sizes['K']}"
                )
            r = r[keep]
            mix = r @ palette[: sizes["K"]].astype(np.float64) / np.clip(r.sum(-1, keepdims=True), 1e-12, None)
            kwargs["colors"] = np.clip(mix.round(), 0, 255).astype(np.uint8)
        else:
            kwargs["colors"] = np.full((int(keep.sum()), 3), 150, dtype=np.uint8)
        logs.append((f"world/{name}/voxels", rr.Points3D(p[keep], radii=0.0012, **kwargs)))
    if (means is None) != (covariances is None):
        raise TorchhandError("means and covariances: expected both or neither")
    if means is not None:
        mu = as_numpy(means, "means")
        check_shape(mu, "K 3", "means", sizes=sizes)
        cov = as_numpy(covariances, "covariances")
        check_shape(cov, "K 3 3", "covariances", sizes=sizes)
        half, quat = ellipsoid_axes(cov, sigma)
        ell = rr.Ellipsoids3D(
            centers=mu, half_sizes=half, quaternions=quat, class_ids=np.arange(len(mu)) % NUM_SEGMENTS,
            line_radii=0.0003,
        )  # fmt: skip
        logs.append((f"world/{name}/gaussians", ell))
    kp = tk = None
    if keypoints is not None:
        kp = as_numpy(keypoints, "keypoints")
        check_shape(kp, f"{NUM_KEYPOINTS} 3", "keypoints")
        logs.append((f"world/{name}/skeleton", rr.LineStrips3D(kp[np.asarray(SKELETON)], radii=0.0015)))
        logs.append((f"world/{name}/keypoints", rr.Points3D(kp, radii=0.0025)))
    if true_keypoints is not None:
        tk = as_numpy(true_keypoints, "true_keypoints")
        check_shape(tk, f"{NUM_KEYPOINTS} 3", "true_keypoints")
        if truth:
            bones = tk[np.asarray(SKELETON)]
            logs.append(("world/truth/skeleton", rr.LineStrips3D(bones, radii=0.001, colors=(40, 40, 40))))
    if kp is not None and tk is not None:
        err = float(np.linalg.norm(kp - tk, axis=-1).mean()) * 1e3
        logs.append((f"metrics/keypoint_error_mm/{name}", rr.Scalars(err)))
    if loglik is not None:
        ll = float(as_numpy(loglik, "loglik"))
        if math.isfinite(ll):
            logs.append((f"metrics/loglik/{name}", rr.Scalars(ll)))
    if quality is not None:
        q = float(as_numpy(quality, "quality"))
        if math.isfinite(q) and q >= 0:
            logs.append((f"metrics/quality/{name}", rr.Scalars(q)))
    if lost is not None:
        logs.append((f"metrics/lost/{name}", rr.Scalars(float(bool(as_numpy(lost, "lost"))))))
    rr.set_time(timeline, sequence=int(frame), recording=recording)
    for entity, archetype in logs:
        rr.log(entity, archetype, recording=recording)


#: what :func:`log_result` reads of a result, and the shape of each (one sequence)
_RESULT_FIELDS = (("pose", f"T {NUM_PARAMS}"), ("keypoints", f"T {NUM_KEYPOINTS} 3"), ("loglik", "T"), ("empty", "T"),
                  ("quality", "T"), ("lost", "T"))  # fmt: skip
_OPTIONAL_FIELDS = ("empty", "quality", "lost")


def _result_fields(result) -> dict[str, np.ndarray]:
    """``pose (T, 27)``, ``keypoints (T, 21, 3)`` and ``loglik (T,)`` (and ``empty``, ``quality`` and ``lost``
    ``(T,)`` when present) of a :class:`~torchhand.estimate.TrackResult` of one sequence (``S = 1``) or a
    :func:`~torchhand.data.read_result` dict."""
    get = result.get if isinstance(result, Mapping) else (lambda k: getattr(result, k, None))
    out = {}
    for k, spec in _RESULT_FIELDS:
        v = get(k)
        if v is None:
            if k in _OPTIONAL_FIELDS:
                continue
            raise TorchhandError(f"result: expected a {k!r} field (a TrackResult or a read_result dict)")
        a = as_numpy(v, f"result.{k}")
        if a.ndim == len(spec.split()) + 1:  # a TrackResult: the sequence axis first
            if a.shape[0] != 1:
                raise ShapeError(
                    f"result.{k}: expected one sequence (S = 1, e.g. TrackResult.sequence(s)), got {a.shape}"
                )
            a = a[0]
        out[k] = a
    sizes: dict[str, int] = {}
    for k, spec in _RESULT_FIELDS:
        if k in out:
            check_shape(out[k], spec, f"result.{k}", sizes=sizes)
    return out


def log_result(
    result,
    model,
    points=None,
    mask=None,
    *,
    labels=None,
    true_keypoints=None,
    frames: Sequence[int] | None = None,
    name: str = "estimate",
    truth: bool = True,
    sigma: float = 2.0,
    recording=None,
    timeline: str = "frame",
) -> int:
    """Log every frame of one tracked sequence with :func:`log_frame`; returns the number of frames logged.

    Args:
        result: a :class:`~torchhand.estimate.TrackResult` of one sequence (``S = 1``, e.g. ``track(...).sequence(0)``)
            or a :func:`~torchhand.data.read_result` dict: ``pose (T, 27)``, ``keypoints (T, 21, 3)``, ``loglik (T,)``,
            and when it has them ``quality (T,)`` and ``lost (T,)`` (logged as time series, see :func:`log_frame`).
        model: the :class:`~torchhand.hand.model.HandModel` it was tracked with: the Gaussians of the estimated poses.
        points: ``(T, N, 3)`` voxels with ``mask (T, N)`` (optional): coloured by ``labels (T, N)`` when given,
            else by the responsibilities of the estimated Gaussians (an E-step with equal mixing weights and no
            outlier component: result files do not store the fitted weights).
        true_keypoints: ``(T, 21, 3)`` ground truth (optional): the truth skeleton (when ``truth``) and the error.
        frames: which frames (default all); each is logged at its own index on ``timeline``.
        name, sigma, recording, timeline: as for :func:`log_frame`.

    Frames the result marks ``empty`` (no voxels: no estimate) get no Gaussians, skeleton or metrics.
    """
    import_rerun()
    from torchhand.estimate.mixture import e_step

    f = _result_fields(result)
    T = f["pose"].shape[0]
    frames = list(range(T)) if frames is None else [int(t) for t in frames]
    if any(not 0 <= t < T for t in frames):
        raise TorchhandError(f"frames: expected indices in [0, {T}), got {frames}")
    pose = torch.as_tensor(f["pose"][frames], dtype=model.dtype, device=model.device)
    with torch.no_grad():
        means, covs = model.gaussians(pose)
    means, covs = means.double().cpu(), covs.double().cpu()
    seq = {}
    for key, value, spec in (("points", points, "T N 3"), ("mask", mask, "T N"), ("labels", labels, "T N"),
                             ("true_keypoints", true_keypoints, f"T {NUM_KEYPOINTS} 3")):  # fmt: skip
        if value is not None:
            a = as_numpy(value, key)
            check_shape(a, spec, key, sizes={"T": T, **({"N": seq["points"].shape[1]} if "points" in seq else {})})
            seq[key] = a
    empty = f.get("empty", np.zeros(T, dtype=bool))
    for i, t in enumerate(frames):
        resp = None
        if "points" in seq and "labels" not in seq:
            p = torch.as_tensor(seq["points"][t][None], dtype=torch.float64)
            m = (
                torch.ones(p.shape[:2], dtype=torch.bool)
                if "mask" not in seq
                else torch.as_tensor(seq["mask"][t][None])
            )
            cov = covs[i][None]
            resp, _ = e_step(
                p, m, means[i][None], torch.linalg.inv(cov), torch.logdet(cov),
                torch.full((1, NUM_SEGMENTS), -math.log(NUM_SEGMENTS), dtype=torch.float64),
            )  # fmt: skip
            resp = resp[0]
        fit = not bool(empty[t])
        log_frame(
            t,
            seq["points"][t] if "points" in seq else None,
            seq["mask"][t] if "mask" in seq else None,
            labels=seq["labels"][t] if "labels" in seq else None,
            responsibilities=resp,
            means=means[i] if fit else None,
            covariances=covs[i] if fit else None,
            keypoints=f["keypoints"][t] if fit else None,
            true_keypoints=seq["true_keypoints"][t] if "true_keypoints" in seq else None,
            loglik=f["loglik"][t] if fit else None,
            quality=f["quality"][t] if fit and "quality" in f else None,
            lost=f["lost"][t] if fit and "lost" in f else None,
            name=name, truth=truth, sigma=sigma, recording=recording, timeline=timeline,
        )  # fmt: skip
    return len(frames)
