"""Observations of a hand: calibrated cameras, silhouettes, voxel sets, shape-from-silhouette, simulation.

Everything here works on tensors; file formats live in :mod:`torchhand.data`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from torchhand.lazy import lazy_exports

_LAZY = {
    "Cameras": "torchhand.observe.cameras",
    "default_rig": "torchhand.observe.cameras",
    "Grid": "torchhand.observe.grid",
    "ProjectionCache": "torchhand.observe.sfs",
    "carve": "torchhand.observe.sfs",
    "render_silhouettes": "torchhand.observe.render",
    "fill_cylinders": "torchhand.observe.voxels",
    "SimulationConfig": "torchhand.observe.simulate",
    "simulate_voxels": "torchhand.observe.simulate",
    "render_sequence": "torchhand.observe.simulate",
    "visual_hull": "torchhand.observe.simulate",
    "random_rig": "torchhand.observe.rigs",
    "place_in_view": "torchhand.observe.rigs",
    "Placement": "torchhand.observe.rigs",
}
__getattr__, __dir__ = lazy_exports(__name__, _LAZY)

if TYPE_CHECKING:
    from torchhand.observe.cameras import Cameras, default_rig
    from torchhand.observe.grid import Grid
    from torchhand.observe.render import render_silhouettes
    from torchhand.observe.rigs import Placement, place_in_view, random_rig
    from torchhand.observe.sfs import ProjectionCache, carve
    from torchhand.observe.simulate import SimulationConfig, render_sequence, simulate_voxels, visual_hull
    from torchhand.observe.voxels import fill_cylinders

__all__ = list(_LAZY)
