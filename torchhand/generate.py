"""``torchhand generate``: synthetic training labels in shards, resumable and sharded over processes.

A run of ``samples`` samples is cut into shards of ``shard_size`` (the last one may be shorter), written to
``out/shard_NNNNN.h5`` in the label format (:mod:`torchhand.data.labels`), plus ``out/manifest.json`` (the
config, versions, per-shard sample ranges, sizes and SHA-256 checksums), written last and atomically.

- **Deterministic**: shard ``k`` depends only on the config and ``k`` (its random numbers come from a generator
  seeded by ``(seed, k)``), so any shard can be regenerated alone (``shards=[3, 7]``) bit for bit, and the output
  is the same for any number of processes. The shard size is part of the config.
- **Resumable**: a shard file exists only complete (atomic writes), and records the hash of the config that made
  it; a rerun of the same command writes only the shards that are missing (or were made with another config).
- **Scale-out**: under ``torchrun`` rank ``r`` of ``w`` takes the shards ``k % w == r``; rank 0 writes the manifest
  after all ranks are done. ``shards=`` serves the job arrays of a cluster scheduler (each job a list of shards;
  a final run without ``shards`` completes nothing and writes the manifest).

Presets:

- ``voxels``: filled-solid voxels with segment labels as points + mask and as a ``grid_size^3`` occupancy grid in
  a hand-centred cube, the pose, keypoints, the hand's shape vector and side;
- ``multiview``: everything of ``voxels``, plus a random rig per shard: each sample's cameras, silhouettes, 2D
  keypoints with their in-image flags, and the carved visual hull as points + mask and as a grid.

Poses come from the pose prior, one random hand per shard.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from tqdm.auto import tqdm

from torchhand.atomic import atomic_write_text
from torchhand.errors import TorchhandError, check_device
from torchhand.hand.anthropometry import sample_shapes
from torchhand.hand.prior import PosePrior, uniform_rotations
from torchhand.hand.shape import HandShape
from torchhand.layout import PALM_R

__all__ = ["GENERATE_FORMAT", "GenerateConfig", "shard_plan", "generate_shard", "generate", "config_hash"]

GENERATE_FORMAT = "torchhand.generate"
PRESETS = ("voxels", "multiview")


@dataclass
class GenerateConfig:
    """What :func:`generate` makes (everything that changes a sample is part of :func:`config_hash`).

    Attributes:
        preset: ``"voxels"``.
        samples: the number of samples. shard_size: samples per shard. seed: of every random number.
        out: the output folder. device: where samples are computed (results are stored from the CPU).
        voxel_size: voxel edge (m). grid_size: cells per side of the occupancy cube.
        poses: ``"prior"`` (:class:`torchhand.hand.prior.PosePrior`: grasp-like modes, no interpenetration, uniform
            orientation) or ``"uniform"`` (independent uniform joint angles, ``joint_margin`` rad inside their
            limits, uniform orientation).
        joint_margin: see ``poses``.
        cameras, resolution: the ``multiview`` rig: one random rig per shard
            (:func:`torchhand.observe.rigs.random_rig`) of ``cameras`` square images; each sample's palm is placed
            so the whole hand lies inside every image (:func:`~torchhand.observe.rigs.place_in_view`).
        jitter, outliers: ranges ``(lo, hi)`` of per-sample voxel noise, each sample's value uniform in the range:
            Gaussian jitter (m, std) and uniform clutter (points per voxel).
        wrist: the probability that a sample's voxels hold a forearm blob (``voxels`` preset only).
        erode, dilate: ranges ``(lo, hi)`` of whole pixels by which a ``multiview`` sample's silhouettes are
            eroded, then dilated (each sample's count uniform in the range, ends included).
        flip: a range ``(lo, hi)`` of the fraction of a ``multiview`` sample's pixels flipped.
        missing_camera: the probability that one camera of a ``multiview`` sample (uniform among its cameras)
            is blank; its hull is then carved from the other cameras.
        hands: ``"random"`` (one hand per shard from the published anthropometry,
            :func:`torchhand.hand.anthropometry.sample_shapes`, left or right at random) or ``"default"`` (the
            default right hand). Every sample stores its hand's ``shape`` vector and ``side``.
        shards: only these shard indices (None: all).
        progress: show a progress bar over shards.
    """

    preset: str = "voxels"
    samples: int = 1000
    shard_size: int = 256
    seed: int = 0
    out: str = "labels"
    device: str = "cpu"
    voxel_size: float = 0.003
    grid_size: int = 64
    poses: str = "prior"
    hands: str = "random"
    cameras: int = 8
    resolution: int = 256
    jitter: tuple[float, float] = (0.0, 0.0)
    outliers: tuple[float, float] = (0.0, 0.0)
    wrist: float = 0.0
    erode: tuple[int, int] = (0, 0)
    dilate: tuple[int, int] = (0, 0)
    flip: tuple[float, float] = (0.0, 0.0)
    missing_camera: float = 0.0
    joint_margin: float = 0.05
    shards: list[int] | None = None
    progress: bool = False

    def __post_init__(self):
        if self.poses not in ("prior", "uniform"):
            raise TorchhandError(f"poses: expected 'prior' or 'uniform', got {self.poses!r}")
        for name, hi, whole in (("jitter", 0.01, False), ("outliers", 1.0, False), ("erode", 8, True),
                                ("dilate", 8, True), ("flip", 0.5, False)):  # fmt: skip
            setattr(self, name, _noise_range(name, getattr(self, name), hi, whole))
        for name in ("wrist", "missing_camera"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not 0 <= v <= 1:
                raise TorchhandError(f"{name}: expected a probability in [0, 1], got {v!r}")
        silhouette_noise = any(getattr(self, n)[1] > 0 for n in ("erode", "dilate", "flip")) or self.missing_camera
        if silhouette_noise and self.preset != "multiview":
            raise TorchhandError("erode, dilate, flip and missing_camera: silhouette noise needs the multiview preset")
        if self.wrist > 0 and self.preset == "multiview":
            raise TorchhandError("wrist: the multiview preset renders no forearm; use it with the voxels preset")
        if self.hands not in ("random", "default"):
            raise TorchhandError(f"hands: expected 'random' or 'default', got {self.hands!r}")
        if self.preset not in PRESETS:
            raise TorchhandError(f"preset: expected one of {list(PRESETS)}, got {self.preset!r}")
        for name in ("samples", "shard_size", "grid_size", "cameras", "resolution"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise TorchhandError(f"{name}: expected an int >= 1, got {v!r}")
        if not (isinstance(self.seed, int) and self.seed >= 0):
            raise TorchhandError(f"seed: expected an int >= 0, got {self.seed!r}")
        if not (0 < self.voxel_size <= 0.02):
            raise TorchhandError(f"voxel_size: expected a size in (0, 0.02] m, got {self.voxel_size!r}")
        if not (0 <= self.joint_margin < 0.5):
            raise TorchhandError(f"joint_margin: expected a margin in [0, 0.5) rad, got {self.joint_margin!r}")
        n = self.num_shards
        if self.shards is not None:
            bad = [k for k in self.shards if not (isinstance(k, int) and 0 <= k < n)]
            if bad:
                raise TorchhandError(f"shards: expected indices in [0, {n}), got {bad}")

    @classmethod
    def from_json(cls, path: str | os.PathLike, **overrides) -> GenerateConfig:
        """A config from a JSON object of field names (``GEN.json``), with ``overrides`` on top."""
        try:
            with open(path) as f:
                fields = json.load(f)
        except (OSError, ValueError) as e:
            raise TorchhandError(f"{path}: not a readable JSON config ({e})") from None
        known = {f.name for f in dataclasses.fields(cls)}
        if not isinstance(fields, dict) or set(fields) - known:
            extra = sorted(set(fields) - known) if isinstance(fields, dict) else type(fields).__name__
            raise TorchhandError(f"{path}: expected a JSON object of {sorted(known)}, got {extra}")
        return cls(**{**fields, **overrides})

    @property
    def num_shards(self) -> int:
        return math.ceil(self.samples / self.shard_size)


def _noise_range(name: str, v, hi: float, whole: bool) -> tuple:
    """A per-sample noise range ``[lo, hi]`` checked to lie in ``[0, hi]`` (whole numbers for pixel counts)."""
    unit = " of whole pixels" if whole else ""
    try:
        lo_v, hi_v = (float(x) for x in v)
    except (TypeError, ValueError):
        raise TorchhandError(f"{name}: expected a range [lo, hi]{unit}, got {v!r}") from None
    if (whole and not (lo_v.is_integer() and hi_v.is_integer())) or not 0 <= lo_v <= hi_v <= hi:
        raise TorchhandError(f"{name}: expected {'whole pixels ' if whole else ''}0 <= lo <= hi <= {hi}, got {v!r}")
    return (int(lo_v), int(hi_v)) if whole else (lo_v, hi_v)


def config_hash(config: GenerateConfig) -> str:
    """SHA-256 (hex, 16 digits) of the settings that change samples (not ``out``, ``device``, ``shards``,
    ``progress``), and of the package version: shards with another hash are made again on resume."""
    from torchhand.version import __version__

    keep = {k: v for k, v in dataclasses.asdict(config).items() if k not in ("out", "device", "shards", "progress")}
    text = json.dumps({"version": __version__, **keep}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def shard_plan(config: GenerateConfig) -> list[tuple[int, int, int]]:
    """``(shard index, first sample, number of samples)`` of every shard."""
    return [
        (k, k * config.shard_size, min(config.shard_size, config.samples - k * config.shard_size))
        for k in range(config.num_shards)
    ]


def _noise(config: GenerateConfig, count: int, g: torch.Generator, device) -> dict:
    """The per-sample noise of a shard, drawn from its generator (nothing is drawn for a zero range)."""
    noise: dict = {"generator": torch.Generator(device=device).manual_seed(int(torch.randint(2**62, (), generator=g)))}
    for name in ("jitter", "outliers"):
        lo, hi = getattr(config, name)
        if hi > 0:
            noise[name] = (lo + (hi - lo) * torch.rand(count, generator=g, dtype=torch.float64)).to(device)
    if config.wrist > 0:
        noise["wrist"] = (torch.rand(count, generator=g) < config.wrist).to(device)
    for name in ("erode", "dilate"):
        lo, hi = getattr(config, name)
        if hi > 0:
            noise[name] = torch.randint(lo, hi + 1, (count,), generator=g).to(device)
    lo, hi = config.flip
    if hi > 0:
        noise["flip"] = (lo + (hi - lo) * torch.rand(count, generator=g, dtype=torch.float64)).to(device)
    if config.missing_camera > 0:
        which = torch.randint(config.cameras, (count,), generator=g)
        noise["missing_camera"] = torch.where(torch.rand(count, generator=g) < config.missing_camera, which, -1).to(
            device
        )
    return noise


def generate_shard(config: GenerateConfig, k: int, model=None) -> tuple[dict[str, torch.Tensor], dict]:
    """The samples of shard ``k`` as CPU tensors (the label names of :data:`torchhand.data.labels.LABEL_KEYS`), and
    counts about them: ``grid_outside``, the voxels that fell outside their occupancy cubes (0 unless the cube is
    too small for the hand). ``model`` (the default hand on the device) saves building it for every shard."""
    from torchhand.hand.model import HandModel
    from torchhand.observe.rigs import place_in_view, random_rig
    from torchhand.observe.samples import multiview_samples, voxel_samples

    plan = shard_plan(config)
    if not 0 <= k < len(plan):
        raise TorchhandError(f"shard: expected an index in [0, {len(plan)}), got {k}")
    _, _, count = plan[k]
    g = torch.Generator().manual_seed(config.seed * 1_000_003 + k)
    dev = check_device(config.device)
    shape = None
    if config.hands == "random":  # one hand and side per shard, drawn first from the shard's generator
        shape = sample_shapes(1, generator=g, names=[f"generated_{config.seed}_{k}"])[0]
        side = "left" if bool(torch.rand((), generator=g) < 0.5) else "right"
        model = HandModel.from_shape(shape, side=side).to(dev)
    elif model is None:
        model = HandModel().to(dev)
    if config.poses == "prior":
        poses = PosePrior(model).sample(count, generator=g, orientation="uniform")
    else:
        poses = model.random_pose(count, generator=g, margin=config.joint_margin).cpu()
        poses[:, PALM_R] = uniform_rotations(count, g).to(poses.dtype)
    stats = {}
    if config.preset == "multiview":
        rig = random_rig(config.cameras, (config.resolution, config.resolution), generator=g, dtype=model.dtype)
        placed = place_in_view(model, poses.to(dev), rig, min_views=config.cameras, generator=g)
        if not bool(placed.accepted.all()):
            missing = int((~placed.accepted).sum())
            raise TorchhandError(f"shard {k}: {missing} samples could not be placed inside all {config.cameras} images")
        stats["placement_rejection_rate"] = float(placed.rejection_rate)
        noise = _noise(config, count, g, dev)
        out = multiview_samples(model, placed.poses, rig.to(device=dev), config.voxel_size, config.grid_size, **noise)
        stats["hull_outside"] = int(out.pop("hull_outside").sum())
    else:
        out = voxel_samples(model, poses.to(dev), config.voxel_size, config.grid_size, **_noise(config, count, g, dev))
    stats["grid_outside"] = int(out.pop("grid_outside").sum())
    out["shape"] = (HandShape() if shape is None else shape).to_vector().expand(count, -1)
    return {name: v.cpu() for name, v in out.items()}, stats


def _shard_path(out: Path, k: int) -> Path:
    return out / f"shard_{k:05d}.h5"


def _complete(path: Path, chash: str, count: int) -> dict | None:
    """The attributes of ``path`` when it is a readable shard of this config with ``count`` samples, else None."""
    from torchhand.data import hdf5
    from torchhand.data.labels import inspect_label_shard
    from torchhand.errors import FileFormatError

    if not path.exists():
        return None
    try:
        with hdf5.open_file(path) as f:
            info = inspect_label_shard(str(path), f)
    except (FileFormatError, OSError):
        return None
    return info.attrs if info.attrs.get("config_hash") == chash and info.num_samples == count else None


def generate(config: GenerateConfig) -> dict | None:
    """Make the shards of ``config`` that are missing, then (on rank 0, with every shard present) the manifest.

    Returns the manifest dict (``None`` on other ranks, or when shards are still missing because ``shards``
    named only some).
    """
    from torchhand.data.labels import file_sha256, write_label_shard
    from torchhand.hand.model import HandModel
    from torchhand.runtime import all_gather, setup_distributed, teardown_distributed

    check_device(config.device)
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    place, device = setup_distributed(config.device)
    try:
        chash = config_hash(config)
        plan = shard_plan(config)
        wanted = plan if config.shards is None else [plan[k] for k in sorted(set(config.shards))]
        mine = [p for i, p in enumerate(wanted) if i % place.world_size == place.rank]
        model = HandModel().to(device) if config.hands == "default" else None
        made, t0 = 0, time.perf_counter()
        for k, first, count in tqdm(mine, desc="shards", unit="shard", disable=not config.progress):
            path = _shard_path(out, k)
            if _complete(path, chash, count) is not None:
                continue
            samples, stats = generate_shard(dataclasses.replace(config, device=device), k, model)
            attrs = {"config_hash": chash, "shard": k, "preset": config.preset, "seed": config.seed, **stats}
            write_label_shard(path, samples, first_sample=first, attrs=attrs)
            made += 1
        seconds = time.perf_counter() - t0
        counts = all_gather(place, (made, seconds))
        if place.rank != 0:
            return None
        attrs = [_complete(_shard_path(out, k), chash, count) for k, _, count in plan]  # one read per shard
        if any(a is None for a in attrs):
            return None
        from torchhand.version import __version__

        manifest = {
            "format": GENERATE_FORMAT,
            "version": 1,
            "torchhand": __version__,
            "torch": torch.__version__,
            "config": {k: v for k, v in dataclasses.asdict(config).items() if k not in ("out", "shards", "progress")},
            "config_hash": chash,
            "samples": config.samples,
            "made_now": sum(c[0] for c in counts),
            "seconds_now": max(c[1] for c in counts),
            "processes": place.world_size,
            "shards": [
                {
                    "file": _shard_path(out, k).name,
                    "first_sample": first,
                    "samples": count,
                    "bytes": os.path.getsize(_shard_path(out, k)),
                    "sha256": file_sha256(_shard_path(out, k)),
                    **{a: shard_attrs.get(a) for a in ("grid_outside", "hull_outside", "placement_rejection_rate")},
                }
                for (k, first, count), shard_attrs in zip(plan, attrs)
            ],
        }
        atomic_write_text(out / "manifest.json", json.dumps(manifest, indent=2) + "\n")
        return manifest
    finally:
        teardown_distributed(place)
