"""Simulated observations of a posed hand: filled-cylinder voxels, silhouettes from a rig, visual hulls.

The voxel simulator and the renderer use the same solids (the model's cylinders, plus an optional forearm
cylinder below the palm), so voxel and silhouette data agree.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tqdm.auto import tqdm

from torchhand.data.io import Sequence
from torchhand.errors import ObservationError, TorchhandError
from torchhand.hand.model import HandModel
from torchhand.observe import morphology, render, voxels
from torchhand.observe.cameras import Cameras, check_visibility, default_rig
from torchhand.observe.grid import Grid
from torchhand.observe.sfs import ProjectionCache, carve, occupancy_to_points

__all__ = [
    "SimulationConfig",
    "solids",
    "simulate_voxels",
    "render_sequence",
    "visual_hull",
    "carve_sequence",
    "simulate_sequence",
]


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

    def __post_init__(self):
        if self.voxels not in ("cylinders", "hull", "none"):
            raise TorchhandError(f"voxels: expected 'cylinders', 'hull' or 'none', got {self.voxels!r}")
        if not self.voxel_size > 0:
            raise TorchhandError(f"voxel_size: expected > 0, got {self.voxel_size}")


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


def simulate_voxels(model: HandModel, poses: torch.Tensor, config: SimulationConfig | None = None):
    """Filled-cylinder voxels of ``poses (T, 27)`` with the configured noise.

    Returns ``points (T, N, 3)``, ``mask (T, N)``, ``labels (T, N)`` (segment index, -1 for wrist and clutter).
    """
    config = config or SimulationConfig()
    g = torch.Generator(device=poses.device).manual_seed(config.seed)
    start, end, radius, labels = solids(model, poses, config.wrist)
    pts, mask, lab = voxels.fill_cylinders(start, end, radius, labels, config.voxel_size)
    return _voxel_noise(pts, mask, lab, config, g)


def _voxel_noise(pts, mask, lab, config, g):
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
    g = torch.Generator(device=poses.device).manual_seed(config.seed + 1)
    start, end, radius, _ = solids(model, poses, config.wrist)
    check_visibility(cameras, (start.reshape(-1, 3).amin(0), start.reshape(-1, 3).amax(0)))
    cams = cameras.to(device=poses.device, dtype=poses.dtype)
    out = []
    for i in range(0, poses.shape[0], chunk):
        out.append(render.render_silhouettes(start[i : i + chunk], end[i : i + chunk], radius, cams))
    sil = torch.cat(out)
    if config.erode:
        sil = morphology.erode(sil, config.erode)
    if config.dilate:
        sil = morphology.dilate(sil, config.dilate)
    if config.flip > 0:
        sil = render.flip_pixels(sil, config.flip, generator=g)
    if config.missing_camera is not None:
        sil = render.drop_camera(sil, config.missing_camera)
    return sil


def visual_hull(
    silhouettes: torch.Tensor,
    cameras: Cameras,
    voxel_size: float = 0.003,
    min_cameras: int | None = None,
    dilate: int = 1,
    chunk: int = 16,
    progress: bool = False,
) -> tuple[torch.Tensor, torch.Tensor, Grid]:
    """Carve every frame of ``silhouettes (T, C, H, W)`` on one grid that covers all frames' hulls.

    Returns ``points (T, N, 3)``, ``mask (T, N)`` and the grid.
    """
    T = silhouettes.shape[0]
    lo, hi = None, None
    for t in range(T):
        g = Grid.from_silhouettes(silhouettes[t], cameras, voxel_size, min_cameras=min_cameras)
        a, b = g.bounds()
        lo = a if lo is None else torch.minimum(lo, a)
        hi = b if hi is None else torch.maximum(hi, b)
    grid = Grid.from_box(lo, hi, voxel_size)
    pts, masks = [], []
    projections = ProjectionCache(1)  # one grid for the whole sequence: projected once
    for i in tqdm(range(0, T, chunk), desc="carving", disable=not progress, leave=False):
        occ = carve(silhouettes[i : i + chunk], cameras, grid, min_cameras, dilate, projection=projections)
        p, m = occupancy_to_points(occ, grid)
        pts.append(p)
        masks.append(m)
    N = max(p.shape[1] for p in pts)
    points = torch.cat([torch.nn.functional.pad(p, (0, 0, 0, N - p.shape[1])) for p in pts])
    mask = torch.cat([torch.nn.functional.pad(m, (0, N - m.shape[1])) for m in masks])
    return points.to(silhouettes.device), mask, grid


def carve_sequence(
    seq: Sequence, voxel_size: float = 0.003, min_cameras: int | None = None, dilate: int = 1, device="cpu"
) -> tuple[torch.Tensor, torch.Tensor]:
    """Visual-hull voxels ``points (T, N, 3)`` float32 and ``mask (T, N)`` (on the CPU) of a sequence's
    silhouettes and cameras (see :func:`visual_hull`)."""
    if seq.silhouettes is None or seq.cameras_K.shape[0] == 0:
        raise ObservationError("the sequence has no silhouettes to carve")
    cams = Cameras(seq.cameras_K, seq.cameras_T_cam_world, tuple(int(v) for v in seq.image_size)).to(device=device)
    points, mask, _ = visual_hull(seq.silhouettes.to(device), cams, voxel_size, min_cameras, dilate)
    return points.float().cpu(), mask.cpu()


def simulate_sequence(
    model: HandModel,
    poses: torch.Tensor,
    config: SimulationConfig | None = None,
    cameras: Cameras | None = None,
    render_silhouettes: bool = True,
) -> Sequence:
    """A complete sequence (see :mod:`torchhand.data.io`): cameras, silhouettes, voxels, ground truth.

    ``cameras`` default to :func:`default_rig` around the palm centre of the first frame. Voxels are the
    filled cylinders (``voxels="cylinders"``), the visual hull carved from the silhouettes (``"hull"``) or
    absent (``"none"``).
    """
    config = config or SimulationConfig()
    if cameras is None:
        centre = poses[:, :3].mean(0).detach().cpu().double()
        cameras = default_rig(config.cameras, config.distance, config.resolution, center=centre)
    sil = None
    if render_silhouettes or config.voxels == "hull":
        sil = render_sequence(model, poses, cameras.to(device=poses.device), config)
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
        points, mask, labels = _voxel_noise(points, mask, labels, config, g)
        labels = None
    cpu = {"device": "cpu"}
    return Sequence(
        cameras_K=cameras.K.float().cpu(),
        cameras_T_cam_world=cameras.T_cam_world.float().cpu(),
        image_size=torch.tensor(cameras.image_size),
        silhouettes=None if sil is None or not render_silhouettes else sil.to(torch.uint8).cpu(),
        points=None if points is None else points.float().to(**cpu),
        mask=None if mask is None else mask.cpu(),
        voxel_size=config.voxel_size if points is not None else None,
        labels=None if labels is None else labels.cpu(),
        pose=poses.float().cpu(),
        keypoints=model.keypoints(poses).float().cpu(),
        param_names=list(model.param_names),
        meta={"hand": model.description.name, "side": model.side, "voxels": config.voxels},
    )
