"""Simulated observations of a posed hand: filled-cylinder voxels, silhouettes from a rig, visual hulls.

The voxel simulator and the renderer use the same solids (the model's cylinders, plus an optional forearm
cylinder below the palm), so voxel and silhouette data agree. Everything here returns tensors; the sequence
file of a simulation is built by :func:`torchhand.data.pipeline.simulate_sequence`.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import torch
from tqdm.auto import tqdm

from torchhand.errors import TorchhandError, TorchhandWarning, check_shape
from torchhand.hand.model import HandModel
from torchhand.layout import PALM_T
from torchhand.observe import morphology, render, voxels
from torchhand.observe.cameras import Cameras, check_visibility, default_rig
from torchhand.observe.grid import Grid, check_voxel_size
from torchhand.observe.sfs import ProjectionCache, carve, occupancy_to_points

__all__ = [
    "HAND_MODELS",
    "SimulationConfig",
    "solids",
    "simulate_voxels",
    "voxel_noise",
    "render_sequence",
    "silhouette_noise",
    "image_coverage",
    "visual_hull",
    "Observations",
    "simulate_observations",
]


#: the observed hands of :attr:`SimulationConfig.hand_model`
HAND_MODELS = ("cylinders", "realistic")


def _check_range(config, name: str, lo: float, hi: float | None, integer: bool = False, optional: bool = False):
    value = getattr(config, name)
    if value is None and optional:
        return
    kind = int if integer else (int, float)
    ok = isinstance(value, kind) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or value < lo or (hi is not None and value > hi):
        want = f"an integer >= {lo}" if integer else (f"a number in [{lo}, {hi}]" if hi is not None else f">= {lo}")
        raise TorchhandError(f"{name}: expected {want}, got {value!r}")


@dataclass
class SimulationConfig:
    """What to simulate.

    Attributes:
        voxel_size: voxel edge (m). voxels: ``"cylinders"`` (filled solids), ``"hull"`` (carved from the
            silhouettes) or ``"none"``.
        cameras, resolution, distance: the default rig (count, square image size in pixels, metres).
        jitter: std of Gaussian noise on voxel positions (m). outliers: fraction of uniformly scattered clutter
            voxels. drop: fraction of voxels removed as missing parts. wrist: add a forearm/wrist blob.
        erode, dilate: silhouette erosion/dilation in pixels. flip: fraction of flipped silhouette pixels.
        missing_camera: index of a camera whose silhouette is blank.
        min_cameras: carving keeps voxels inside at least this many silhouettes (default: all).
        hull_dilate: silhouette dilation before carving (a conservative hull).
        seed: random seed of all noise.
        hand_model: what is observed: ``"cylinders"`` (the model's own solids, the default) or ``"realistic"``
            (the smooth surface of :mod:`torchhand.observe.realistic`, posed by the model's skeleton; no
            ``wrist``). ``voxels="cylinders"`` then means that hand's filled interior.
    """

    voxel_size: float = 0.003
    voxels: str = "cylinders"
    cameras: int = 8
    resolution: int = 256
    distance: float = 0.45
    jitter: float = 0.0
    outliers: float = 0.0
    drop: float = 0.0
    wrist: bool = False
    erode: int = 0
    dilate: int = 0
    flip: float = 0.0
    missing_camera: int | None = None
    min_cameras: int | None = None
    hull_dilate: int = 1
    seed: int = 0
    hand_model: str = "cylinders"

    def __post_init__(self):
        if self.voxels not in ("cylinders", "hull", "none"):
            raise TorchhandError(f"voxels: expected 'cylinders', 'hull' or 'none', got {self.voxels!r}")
        check_voxel_size(self.voxel_size)
        if self.hand_model not in HAND_MODELS:
            raise TorchhandError(f"hand_model: expected one of {HAND_MODELS}, got {self.hand_model!r}")
        if self.hand_model == "realistic" and self.wrist:
            raise TorchhandError("wrist: the realistic hand has no forearm blob; expected wrist=False")
        for name in ("cameras", "resolution"):
            _check_range(self, name, 1, None, integer=True)
        if not (isinstance(self.distance, int | float) and math.isfinite(self.distance) and self.distance > 0):
            raise TorchhandError(f"distance: expected a positive number of metres, got {self.distance!r}")
        _check_range(self, "jitter", 0, None)
        for name in ("outliers", "drop", "flip"):
            _check_range(self, name, 0, 1)
        for name in ("erode", "dilate", "hull_dilate"):
            _check_range(self, name, 0, None, integer=True)
        _check_range(self, "missing_camera", 0, None, integer=True, optional=True)
        _check_range(self, "min_cameras", 1, None, integer=True, optional=True)
        _check_range(self, "seed", 0, None, integer=True)


#: forearm blob: length and radius (m), attached at the wrist keypoint along the palm's -y axis
WRIST_LENGTH, WRIST_RADIUS = 0.06, 0.024


def solids(model: HandModel, poses: torch.Tensor, wrist: bool = False):
    """Cylinders of posed hands: ``start, end (T, P, 3)``, ``radius (P,)``, ``labels (P,)`` (-1 = wrist)."""
    start, end, radius, labels = model.cylinders(poses)
    if wrist:
        T = model.segment_frames(poses)[:, 0]  # palm frames (T, 4, 4)
        w = model.keypoints(poses)[:, 0]  # wrist keypoint
        down = -T[:, :3, 1]
        start = torch.cat([start, (w + 0.3 * WRIST_RADIUS * down)[:, None]], 1)
        end = torch.cat([end, (w + WRIST_LENGTH * down)[:, None]], 1)
        radius = torch.cat([radius, radius.new_tensor([WRIST_RADIUS])])
        labels = torch.cat([labels, labels.new_tensor([-1])])
    return start, end, radius, labels


def simulate_voxels(
    model: HandModel, poses: torch.Tensor, config: SimulationConfig | None = None, wrist: torch.Tensor | None = None
):
    """Filled-cylinder voxels of ``poses (T, 27)`` with the configured noise.

    ``wrist (T,)`` bool, when given, says per frame whether the forearm blob is there (instead of
    ``config.wrist`` for all frames).

    Returns ``points (T, N, 3)``, ``mask (T, N)``, ``labels (T, N)`` (segment index, -1 for wrist and clutter).
    """
    config = config or SimulationConfig()
    g = torch.Generator(device=poses.device).manual_seed(config.seed)
    if config.hand_model == "realistic":
        if wrist is not None:
            raise TorchhandError("wrist: the realistic hand has no forearm blob; expected wrist=None")
        from torchhand.observe.realistic import realistic_voxels

        return voxel_noise(*realistic_voxels(model, poses, config.voxel_size), config, g)
    valid = None
    if wrist is None:
        start, end, radius, labels = solids(model, poses, config.wrist)
    else:
        check_shape(wrist, (poses.shape[0],), "wrist")
        start, end, radius, labels = solids(model, poses, wrist=True)
        valid = torch.ones(start.shape[:2], dtype=torch.bool, device=poses.device)
        valid[:, -1] = wrist.to(device=poses.device, dtype=torch.bool)  # the forearm is the last cylinder
    pts, mask, lab = voxels.fill_cylinders(start, end, radius, labels, config.voxel_size, valid=valid)
    return voxel_noise(pts, mask, lab, config, g)


def voxel_noise(
    pts: torch.Tensor, mask: torch.Tensor, lab: torch.Tensor, config: SimulationConfig, g: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The configured voxel noise (drop, jitter, outliers, in that order) on ``(T, N, ...)`` voxel sets."""
    if config.drop > 0:
        pts, mask, lab = voxels.drop_voxels(pts, mask, lab, config.drop, generator=g)
    if config.jitter > 0:
        pts, mask, lab = voxels.jitter(pts, mask, lab, config.jitter, generator=g)
    if config.outliers > 0:
        pts, mask, lab = voxels.add_outliers(pts, mask, lab, config.outliers, generator=g)
    return pts, mask, lab


def render_sequence(
    model: HandModel, poses: torch.Tensor, cameras: Cameras, config: SimulationConfig | None = None, chunk: int = 8
) -> torch.Tensor:
    """Binary silhouettes ``(T, C, H, W)`` bool of ``poses (T, 27)`` seen by ``cameras``, with silhouette noise."""
    config = config or SimulationConfig()
    if config.hand_model == "realistic":
        return silhouette_noise(_render_realistic_clean(model, poses, cameras), config)
    return silhouette_noise(_render_clean(model, poses, cameras, config.wrist, chunk), config)


def _render_realistic_clean(model: HandModel, poses: torch.Tensor, cameras: Cameras) -> torch.Tensor:
    from torchhand.observe.realistic import realistic_hand, render_realistic

    lo, hi = realistic_hand(model, poses).bounds()
    check_visibility(cameras, (lo.amin(0), hi.amax(0)))
    return render_realistic(model, poses, cameras.to(device=poses.device, dtype=poses.dtype))


def _render_clean(model: HandModel, poses: torch.Tensor, cameras: Cameras, wrist: bool, chunk: int) -> torch.Tensor:
    start, end, radius, _ = solids(model, poses, wrist)
    check_visibility(cameras, (start.reshape(-1, 3).amin(0), start.reshape(-1, 3).amax(0)))
    cams = cameras.to(device=poses.device, dtype=poses.dtype)
    out = []
    for i in range(0, poses.shape[0], chunk):
        out.append(render.render_silhouettes(start[i : i + chunk], end[i : i + chunk], radius, cams))
    return torch.cat(out)


def silhouette_noise(sil: torch.Tensor, config: SimulationConfig) -> torch.Tensor:
    """The configured silhouette noise on bool silhouettes ``(T, C, H, W)``: erosion, dilation, flipped pixels
    (seeded by ``config.seed + 1``), a blank ``missing_camera``."""
    g = torch.Generator(device=sil.device).manual_seed(config.seed + 1)
    if config.erode:
        sil = morphology.erode(sil, config.erode)
    if config.dilate:
        sil = morphology.dilate(sil, config.dilate)
    if config.flip > 0:
        sil = render.flip_pixels(sil, config.flip, generator=g)
    if config.missing_camera is not None:
        sil = render.drop_camera(sil, config.missing_camera)
    return sil


def image_coverage(silhouettes: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Where a hand's silhouettes ``(T, C, H, W)`` lie in the images: ``seen (T, C)`` bool, some pixel on, and
    ``cut (T, C)`` bool, a pixel on at the image border (the hand goes on outside the image)."""
    sil = silhouettes.bool()
    seen = sil.flatten(-2).any(-1)
    border = sil[..., 0, :].any(-1) | sil[..., -1, :].any(-1) | sil[..., :, 0].any(-1) | sil[..., :, -1].any(-1)
    return seen, border


def _warn_coverage(clean: torch.Tensor, config: SimulationConfig) -> None:
    """Warn (:class:`~torchhand.errors.TorchhandWarning`, with counts) about frames whose hand leaves a camera's
    image, and frames seen by fewer cameras than the hull needs (``min_cameras``, all cameras for a hull)."""
    seen, cut = image_coverage(clean)
    T, C = seen.shape
    outside = cut | ~seen
    frames = int(outside.any(1).sum())
    if frames:
        cams = sorted(set(torch.nonzero(outside)[:, 1].tolist()))
        warnings.warn(
            f"{frames} of {T} frames: the hand is not wholly inside the image of camera(s) {cams} "
            f"({int(outside.sum())} frame-camera pairs)",
            TorchhandWarning,
            stacklevel=3,
        )
    need = config.min_cameras if config.min_cameras is not None else (C if config.voxels == "hull" else None)
    if need is not None:
        few = seen.sum(1) < need
        if bool(few.any()):
            warnings.warn(
                f"{int(few.sum())} of {T} frames are seen by fewer than {need} of the {C} cameras "
                f"(min cameras {need}): their hull is empty or partial",
                TorchhandWarning,
                stacklevel=3,
            )


def visual_hull(
    silhouettes: torch.Tensor,
    cameras: Cameras,
    voxel_size: float = 0.003,
    min_cameras: int | None = None,
    dilate: int = 1,
    chunk: int = 16,
    progress: bool = False,
    shared_grid: bool = True,
) -> tuple[torch.Tensor, torch.Tensor, Grid | None]:
    """Carve every frame of ``silhouettes (T, C, H, W)`` on one grid that covers all frames' hulls, or, with
    ``shared_grid=False``, each frame on its own grid around its hull (far less carving when the frames' hands
    are far apart, as in independent samples; the frames' voxels then lie on different lattices).

    Returns ``points (T, N, 3)``, ``mask (T, N)`` and the shared grid (None without one).
    """
    T = silhouettes.shape[0]
    lo, hi = None, None
    frame_grids = []
    for t in range(T):
        g = Grid.from_silhouettes(silhouettes[t], cameras, voxel_size, min_cameras=min_cameras)
        frame_grids.append(g)
        a, b = g.bounds()
        lo = a if lo is None else torch.minimum(lo, a)
        hi = b if hi is None else torch.maximum(hi, b)
    if not shared_grid:
        occs = [(carve(silhouettes[t : t + 1], cameras, g, min_cameras, dilate), g) for t, g in enumerate(frame_grids)]
        found = [occupancy_to_points(occ, g) for occ, g in occs]
        points = voxels.pad_stack([p[0] for p, _ in found], 0.0)
        mask = voxels.pad_stack([m[0] for _, m in found], False)
        return points.to(silhouettes.device), mask, None
    grid = Grid.from_box(lo, hi, voxel_size)
    pts, masks = [], []
    projections = ProjectionCache(1)  # one grid for the whole sequence: projected once
    for i in tqdm(range(0, T, chunk), desc="carving", disable=not progress, leave=False):
        occ = carve(silhouettes[i : i + chunk], cameras, grid, min_cameras, dilate, projection=projections)
        p, m = occupancy_to_points(occ, grid)
        pts.append(p)
        masks.append(m)
    points = voxels.pad_stack([frame for p in pts for frame in p], 0.0)
    mask = voxels.pad_stack([frame for m in masks for frame in m], False)
    return points.to(silhouettes.device), mask, grid


@dataclass
class Observations:
    """Simulated observations of ``T`` posed frames, on the poses' device.

    Attributes:
        cameras: the rig (``C`` cameras). silhouettes: ``(T, C, H, W)`` bool, or None.
        points: ``(T, N, 3)`` voxel centres, mask: ``(T, N)`` bool, labels: ``(T, N)`` long segment index or -1
            (None for a hull, whose voxels carry no segment); all None for ``voxels="none"``.
    """

    cameras: Cameras
    silhouettes: torch.Tensor | None
    points: torch.Tensor | None
    mask: torch.Tensor | None
    labels: torch.Tensor | None


def simulate_observations(
    model: HandModel,
    poses: torch.Tensor,
    config: SimulationConfig | None = None,
    cameras: Cameras | None = None,
    render_silhouettes: bool = True,
) -> Observations:
    """Everything a rig and a voxel sensor would see of ``poses (T, 27)``, with the configured noise.

    ``cameras`` default to :func:`default_rig` around the mean palm centre of the poses. Voxels are the filled
    cylinders (``voxels="cylinders"``), the visual hull carved from the silhouettes (``"hull"``) or absent
    (``"none"``); silhouettes are returned when ``render_silhouettes`` (they are rendered for a hull anyway).
    """
    config = config or SimulationConfig()
    if cameras is None:
        centre = poses[:, PALM_T].mean(0).detach().cpu().double()
        cameras = default_rig(config.cameras, config.distance, config.resolution, center=centre)
    if config.min_cameras is not None and config.min_cameras > cameras.num_cameras:
        raise TorchhandError(
            f"min_cameras: expected at most the rig's {cameras.num_cameras} cameras, got {config.min_cameras}"
        )
    if config.missing_camera is not None and config.missing_camera >= cameras.num_cameras:
        raise TorchhandError(
            f"missing_camera: expected a camera index in [0, {cameras.num_cameras}), got {config.missing_camera}"
        )
    sil = None
    if render_silhouettes or config.voxels == "hull":
        if config.hand_model == "realistic":
            clean = _render_realistic_clean(model, poses, cameras.to(device=poses.device))
        else:
            clean = _render_clean(model, poses, cameras.to(device=poses.device), config.wrist, 8)
        _warn_coverage(clean, config)
        sil = silhouette_noise(clean, config)
    points = mask = labels = None
    if config.voxels == "cylinders":
        points, mask, labels = simulate_voxels(model, poses, config)
    elif config.voxels == "hull":
        points, mask, _ = visual_hull(
            sil, cameras.to(device=poses.device, dtype=poses.dtype), config.voxel_size, config.min_cameras,
            config.hull_dilate,
        )  # fmt: skip
        g = torch.Generator(device=poses.device).manual_seed(config.seed + 2)
        labels = torch.full(mask.shape, -1, dtype=torch.long, device=mask.device)
        points, mask, labels = voxel_noise(points, mask, labels, config, g)
        labels = None
    return Observations(cameras, sil if render_silhouettes else None, points, mask, labels)
