"""Suite ``observe``: silhouette rendering and shape-from-silhouette carving speed.

Public API only; inputs built once on the CPU from fixed seeds and moved to the device; timed through
:func:`benchmarks.timing.measure` (warm-up, CUDA sync inside the timed region, median and IQR, adaptive
repeats); reported per frame for a sweep of batch sizes.

Workloads (``ObserveBenchConfig.workloads``):

- ``pipeline``: ``cameras`` x ``resolution^2`` silhouettes per frame of 19 cylinders in a hand-sized layout
  (:func:`hand_layout`: 4 palm, 5 x 3 finger segments, jittered per frame) by
  :func:`torchhand.observe.render.render_silhouettes`; carving them on a ``pipeline_grid^3`` grid (0.25 m cube)
  with :func:`torchhand.observe.sfs.carve` from a precomputed projection (the steady state of a fixed rig and
  grid), without and with a one-pixel dilation; :func:`~torchhand.observe.sfs.project_grid` (once per rig and
  grid) timed on its own.
- ``carving``: carving against grid size and batch size: silhouettes of one hand pose (fingers flexed 0.4 rad
  at the MCPs) from the hand model's cylinders, rendered once and repeated along the batch; dilation one pixel.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import torch

from benchmarks.suite import Suite, SuiteConfig, check_positive
from benchmarks.timing import check_device, measure, per_frame, print_table
from torchhand.errors import TorchhandError
from torchhand.hand.model import HandModel
from torchhand.layout import DIGITS, PARAM_NAMES
from torchhand.observe.cameras import default_rig
from torchhand.observe.grid import Grid
from torchhand.observe.render import render_silhouettes
from torchhand.observe.sfs import carve, project_grid

__all__ = ["ObserveBenchConfig", "hand_layout", "bench_pipeline", "bench_carving", "run", "show", "SUITE"]

WORKLOADS = ("pipeline", "carving")
#: the grid's cube: 0.25 m on a side, centred on the origin
_HALF_EXTENT = 0.125
#: the MCP flexions of the four fingers (the carving workload's slightly closed hand)
MCP_FLEX = tuple(PARAM_NAMES.index(f"{d}_mcp_flex") for d in DIGITS[1:])


@dataclass
class ObserveBenchConfig(SuiteConfig):
    """Settings of the ``observe`` suite.

    Attributes:
        workloads: which of ``"pipeline"`` and ``"carving"`` to run.
        cameras, resolution: the rig (``default_rig``) of both workloads.
        pipeline_batches, pipeline_grid: frames per call and grid voxels per side of ``pipeline``.
        carve_batches, carve_grids: the ``carving`` sweep (frames per call; grid voxels per side).
        seed: of the cylinder layout's jitter.
    """

    workloads: tuple[str, ...] = WORKLOADS
    cameras: int = 8
    resolution: int = 256
    pipeline_batches: tuple[int, ...] = (1, 8, 32)
    pipeline_grid: int = 64
    carve_batches: tuple[int, ...] = (1, 8, 64, 256)
    carve_grids: tuple[int, ...] = (48, 64, 96)
    seed: int = 0

    QUICK: ClassVar[dict] = {
        "cameras": 4, "resolution": 128, "pipeline_batches": (1, 2), "pipeline_grid": 32,
        "carve_batches": (1, 8), "carve_grids": (32,),
    }  # fmt: skip
    CUDA: ClassVar[dict] = {"carve_batches": (1, 8, 64, 256, 1024)}

    def __post_init__(self) -> None:
        unknown = set(self.workloads) - set(WORKLOADS)
        if unknown or not self.workloads:
            raise TorchhandError(f"workloads: expected some of {list(WORKLOADS)}, got {list(self.workloads)}")
        check_positive(self, ints=("cameras", "resolution", "pipeline_batches", "pipeline_grid", "carve_batches",
                                   "carve_grids"))  # fmt: skip


def _grid(n: int) -> Grid:
    return Grid.from_box([-_HALF_EXTENT] * 3, [_HALF_EXTENT] * 3, 2 * _HALF_EXTENT / n)


def hand_layout(batch: int, seed: int = 0, dtype: torch.dtype = torch.float32):
    """A hand-sized set of 19 cylinders, ``start, end (B, 19, 3)`` and ``radius (19,)``, centred on the origin."""
    starts, ends, radii = [], [], []
    for i in range(4):  # palm: four parallel cylinders, 8 cm long
        x = -0.04 + 0.027 * i
        starts.append([x, -0.08, 0.0])
        ends.append([x, 0.0, 0.0])
        radii.append(0.013)
    for f in range(len(DIGITS)):  # fingers: three segments each, slightly flexed
        x, y, z = -0.045 + 0.022 * f, 0.005, 0.0
        for k, length in enumerate((0.04, 0.025, 0.02)):
            nxt = [x + 0.002, y + length, z + 0.006 * (k + 1)]
            starts.append([x, y, z])
            ends.append(nxt)
            radii.append(0.009 - 0.001 * k)
            x, y, z = nxt[0], nxt[1] + 0.002, nxt[2]
    g = torch.Generator().manual_seed(seed)
    start = torch.tensor(starts, dtype=torch.float64)[None].repeat(batch, 1, 1)
    end = torch.tensor(ends, dtype=torch.float64)[None].repeat(batch, 1, 1)
    jitter = 0.004 * torch.randn(batch, 1, 3, generator=g, dtype=torch.float64)
    wiggle = 0.003 * torch.randn(batch, start.shape[1], 3, generator=g, dtype=torch.float64)
    return (start + jitter).to(dtype), (end + jitter + wiggle).to(dtype), torch.tensor(radii, dtype=dtype)


def bench_pipeline(config: ObserveBenchConfig) -> list[dict]:
    """Rows of ``project_grid`` (batch 1), then ``render``, ``carve(dilate=0)``, ``carve(dilate=1)`` per batch."""
    dev = check_device(config.device)
    cams = default_rig(config.cameras, resolution=config.resolution).to(dev)
    grid = _grid(config.pipeline_grid)
    rows = []

    def record(task: str, batch: int, fn) -> object:
        out, t = measure(fn, dev, config.timing)
        rows.append({"task": task, "grid": config.pipeline_grid, "batch": batch} | per_frame(t, batch))
        return out

    proj = record("project_grid", 1, lambda: project_grid(cams, grid))
    for b in config.pipeline_batches:
        start, end, radius = (x.to(dev) for x in hand_layout(b, config.seed))
        sil = record("render", b, lambda s=start, e=end, r=radius: render_silhouettes(s, e, r, cams))
        for dil in (0, 1):
            record(f"carve(dilate={dil})", b, lambda d=dil, s=sil: carve(s, cams, grid, dilate=d, projection=proj))
    return rows


def bench_carving(config: ObserveBenchConfig) -> list[dict]:
    """Rows of :func:`~torchhand.observe.sfs.carve` per grid size and batch size (ms/frame, frames/s, voxels)."""
    dev = check_device(config.device)
    model = HandModel().to(dev)
    pose = model.rest_pose(1)
    pose[:, list(MCP_FLEX)] = 0.4  # a slightly closed hand
    start, end, radius, _ = model.cylinders(pose)
    rig = default_rig(config.cameras, resolution=config.resolution, device=dev)
    sil = render_silhouettes(start, end, radius, rig)
    rows = []
    for n in config.carve_grids:
        grid = _grid(n)
        proj = project_grid(rig, grid)  # once per rig and grid: the steady state of a fixed rig
        for b in config.carve_batches:
            sils = sil.repeat(b, 1, 1, 1)
            occ, t = measure(
                lambda s=sils, g=grid, p=proj: carve(s, rig, g, dilate=1, projection=p), dev, config.timing
            )
            occupied = occ.flatten(1).sum(1).float().mean().item()
            rows.append({"grid": n, "voxels_per_frame": grid.num_voxels, "occupied_per_frame": occupied, "batch": b}
                        | per_frame(t, b))  # fmt: skip
            del sils, occ
    return rows


def run(config: ObserveBenchConfig) -> dict:
    """The ``observe`` suite: ``{"pipeline": rows, "carving": rows}`` (the workloads asked for)."""
    out: dict = {"cameras": config.cameras, "resolution": config.resolution}
    if "pipeline" in config.workloads:
        out["pipeline"] = bench_pipeline(config)
    if "carving" in config.workloads:
        out["carving"] = bench_carving(config)
    return out


def show(result: dict) -> None:
    rig = f"{result['cameras']} cameras x {result['resolution']}^2 px"
    if "pipeline" in result:
        cols = ["task", "grid", "batch", "ms_per_frame", "ms_per_frame_iqr", "ms_per_frame_min", "call_ms", "repeats"]
        print_table(result["pipeline"], cols, title=f"\nrender and carve 19 cylinders: {rig}")
    if "carving" in result:
        cols = ["grid", "batch", "voxels_per_frame", "occupied_per_frame", "ms_per_frame", "ms_per_frame_iqr",
                "frames_per_s", "repeats"]  # fmt: skip
        print_table(result["carving"], cols, title=f"\ncarving: {rig}")


SUITE = Suite("observe", "silhouette rendering and visual-hull carving against batch and grid size",
              ObserveBenchConfig, run, show)  # fmt: skip
