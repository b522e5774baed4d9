"""Suite ``labels``: the label generator's throughput, size on disk and label correctness, per preset.

Workload: for each preset, ``torchhand generate`` of ``samples`` samples (shards of ``shard_size``, seed
``seed``, random hands, the pose prior, 3 mm voxels, a 64^3 cube; ``multiview``: 8 cameras of 256x256) into a
temporary folder, end to end: shards written and checksummed, the manifest written. Timed once per run after a
warm-up shard (its wall clock, so samples per second include the writing); for each entry of ``processes`` > 1
the same command under ``torchrun --standalone --nproc_per_node=N`` with ``OMP_NUM_THREADS=1`` (its wall clock
includes torchrun's start-up).

Size: the shards' bytes per sample (from the manifest). Correctness, on shard 0 read back: the 3D keypoints
against ``HandModel.from_shape(shape, side).keypoints(pose)``; for ``multiview`` the 2D keypoints against the
projection with the stored cameras, the share of in-image keypoints inside the silhouettes dilated by 2 pixels,
and the share of filled voxels inside the hull (grid cells).

Targets (issue 10, reported, not asserted): ``voxels`` >= 500 samples/s and ``multiview`` >= 50 samples/s on the
2-core CPU (>= 2,000 on a GPU); ``voxels`` <= 20 kB per sample; in-image keypoints inside the dilated
silhouettes >= 98%; hull holds >= 99% of the filled voxels.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import torch

from benchmarks.suite import Suite, SuiteConfig, check_positive
from benchmarks.timing import check_device, print_table, print_targets
from torchhand.errors import TorchhandError

__all__ = ["LabelsBenchConfig", "run", "show", "check_labels", "SUITE"]

TARGET_SAMPLES_PER_S = {"voxels": 500.0, "multiview": 50.0}
TARGET_SAMPLES_PER_S_CUDA = {"multiview": 2000.0}
TARGET_VOXELS_KB = 20.0


@dataclass
class LabelsBenchConfig(SuiteConfig):
    """Settings of the ``labels`` suite: ``presets``, ``samples`` and ``shard_size`` per preset (in the order of
    ``presets``), ``processes`` (1 runs in this process; N > 1 under torchrun), ``seed``, and the generator's
    ``voxel_size``, ``grid_size``, ``cameras``, ``resolution``."""

    presets: tuple[str, ...] = ("voxels", "multiview")
    samples: tuple[int, ...] = (2048, 512)
    shard_size: tuple[int, ...] = (256, 256)
    processes: tuple[int, ...] = (1, 2)
    seed: int = 0
    voxel_size: float = 0.003
    grid_size: int = 64
    cameras: int = 8
    resolution: int = 256
    extra: dict = field(default_factory=dict)  # further GenerateConfig fields (noise settings)

    QUICK: ClassVar[dict] = {"samples": (16, 8), "shard_size": (8, 4), "processes": (1,), "voxel_size": 0.006,
                             "grid_size": 32, "cameras": 4, "resolution": 64}  # fmt: skip
    CUDA: ClassVar[dict] = {"samples": (8192, 4096), "shard_size": (1024, 512), "processes": (1,)}

    def __post_init__(self) -> None:
        self.presets, self.samples = tuple(self.presets), tuple(self.samples)
        self.shard_size, self.processes = tuple(self.shard_size), tuple(self.processes)
        check_positive(self, ints=("samples", "shard_size", "processes", "grid_size", "cameras", "resolution"),
                       floats=("voxel_size",))  # fmt: skip
        if not (len(self.presets) == len(self.samples) == len(self.shard_size)) or not self.presets:
            raise TorchhandError(
                f"presets, samples, shard_size: expected one entry each per preset, got {self.presets}, "
                f"{self.samples}, {self.shard_size}"
            )
        unknown = [p for p in self.presets if p not in TARGET_SAMPLES_PER_S]
        if unknown:
            raise TorchhandError(f"presets: expected some of {list(TARGET_SAMPLES_PER_S)}, got {unknown}")


def _config(config: LabelsBenchConfig, preset: str, samples: int, shard_size: int, out: Path, device: str):
    from torchhand.generate import GenerateConfig

    return GenerateConfig(
        preset=preset, samples=samples, shard_size=shard_size, seed=config.seed, out=str(out), device=device,
        voxel_size=config.voxel_size, grid_size=config.grid_size, cameras=config.cameras,
        resolution=config.resolution, **config.extra,
    )  # fmt: skip


def _torchrun(gen, processes: int) -> float:
    """Wall seconds of ``gen`` made by ``processes`` torchrun ranks (``--config`` file, one thread each)."""
    from dataclasses import asdict

    out = Path(gen.out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = {k: v for k, v in asdict(gen).items() if k not in ("out", "device", "shards", "progress")}
    path = out.parent / f"{out.name}.json"
    path.write_text(json.dumps(cfg))
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={processes}",
           "-m", "torchhand", "generate", "--config", str(path), "--out", str(out), "--device", gen.device]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    t0 = time.perf_counter()
    done = subprocess.run(cmd, env=env, capture_output=True, text=True)
    seconds = time.perf_counter() - t0
    if done.returncode != 0:
        raise TorchhandError(f"torchrun generate failed ({done.returncode}): {done.stderr.strip()[-400:]}")
    return seconds


def check_labels(shard: dict[str, torch.Tensor], preset: str, voxel_size: float) -> dict:
    """Correctness figures of one shard read back (:func:`torchhand.data.labels.read_label_shard`)."""
    from torchhand.hand.model import HandModel
    from torchhand.hand.shape import HandShape
    from torchhand.observe.morphology import dilate

    side = ("right", "left")[int(shard["side"][0])]
    hand = HandModel.from_shape(HandShape.from_vector(shard["shape"][0].double()), side=side, dtype=torch.float64)
    kp = hand.keypoints(shard["pose"].double())
    out = {"keypoint_error_m": float((kp - shard["keypoints"].double()).norm(dim=-1).max())}
    if preset != "multiview":
        return out
    T, K = shard["T_cam_world"].double(), shard["K"].double()
    x = (T[:, :, None, :3, :3] @ shard["keypoints"].double()[:, None, :, :, None]).squeeze(-1) + T[:, :, None, :3, 3]
    uvw = (K[:, :, None] @ x[..., None]).squeeze(-1)
    uv = uvw[..., :2] / uvw[..., 2:]
    out["keypoint_2d_error_px"] = float((uv - shard["keypoints_2d"].double()).norm(dim=-1).max())
    sil = dilate(shard["silhouettes"], 2)
    H, W = sil.shape[-2:]
    flag = shard["in_image"]
    u = shard["keypoints_2d"].round().long()
    u0, u1 = u[..., 0].clamp(0, W - 1), u[..., 1].clamp(0, H - 1)
    S, C = flag.shape[:2]
    b, c = torch.arange(S)[:, None, None], torch.arange(C)[None, :, None]
    inside = sil[b, c, u1, u0]
    out["in_image_share"] = float(flag.float().mean())
    out["in_image_in_silhouette"] = float(inside[flag].float().mean()) if bool(flag.any()) else float("nan")
    grid, hull = shard["grid"], shard["hull_grid"]
    out["hull_holds_filled"] = float((grid & hull).sum() / grid.sum().clamp_min(1))
    return out


def run(config: LabelsBenchConfig) -> dict:
    """Rows per preset and process count (samples/s, kB per sample, correctness), targets."""
    from torchhand.data.labels import read_label_shard
    from torchhand.generate import generate

    dev = check_device(config.device)
    rows = []
    with tempfile.TemporaryDirectory(prefix="torchhand_bench_labels_") as tmp:
        for preset, samples, shard_size in zip(config.presets, config.samples, config.shard_size):
            warm = _config(config, preset, min(samples, shard_size), min(samples, shard_size), Path(tmp) / "warm",
                           str(dev))  # fmt: skip
            generate(warm)
            for processes in config.processes:
                out = Path(tmp) / f"{preset}_{processes}"
                gen = _config(config, preset, samples, shard_size, out, str(dev))
                if processes == 1:
                    t0 = time.perf_counter()
                    manifest = generate(gen)
                    seconds = time.perf_counter() - t0
                else:
                    seconds = _torchrun(gen, processes)
                    manifest = json.loads((out / "manifest.json").read_text())
                bytes_ = sum(s["bytes"] for s in manifest["shards"])
                row = {
                    "preset": preset,
                    "processes": processes,
                    "samples": samples,
                    "shard_size": shard_size,
                    "seconds": seconds,
                    "samples_per_s": samples / seconds,
                    "kB_per_sample": bytes_ / samples / 1024,
                    "grid_outside": sum(s.get("grid_outside") or 0 for s in manifest["shards"]),
                    "hull_outside": sum(s.get("hull_outside") or 0 for s in manifest["shards"]),
                }
                if processes == config.processes[0]:
                    shard = read_label_shard(out / manifest["shards"][0]["file"])
                    row.update(check_labels(shard, preset, config.voxel_size))
                rows.append(row)
    best = {p: max(r["samples_per_s"] for r in rows if r["preset"] == p) for p in config.presets}
    targets = {}
    goals = TARGET_SAMPLES_PER_S_CUDA if dev.type == "cuda" else TARGET_SAMPLES_PER_S
    for p in config.presets:
        if p in goals:
            targets[f"{p}_samples_per_s>={goals[p]:g} ({dev.type})"] = best[p] >= goals[p]
    for r in rows:
        if r["preset"] == "voxels" and r["processes"] == config.processes[0]:
            targets[f"voxels_kB_per_sample<={TARGET_VOXELS_KB:g}"] = r["kB_per_sample"] <= TARGET_VOXELS_KB
        if r["preset"] == "multiview" and "in_image_in_silhouette" in r:
            targets["in_image_keypoints_in_dilated_silhouettes>=0.98"] = r["in_image_in_silhouette"] >= 0.98
            targets["hull_holds_filled_voxels>=0.99"] = r["hull_holds_filled"] >= 0.99
    if config.quick:
        targets = {k: "not judged (quick settings)" for k in targets}
    return {"rows": rows, "targets": targets, "torch_threads": torch.get_num_threads()}


def show(result: dict) -> None:
    cols = ["preset", "processes", "samples", "shard_size", "seconds", "samples_per_s", "kB_per_sample",
            "grid_outside", "hull_outside"]  # fmt: skip
    print_table(result["rows"], cols, title="\nlabel generation: end to end (shards written, manifest)")
    cols = ["preset", "keypoint_error_m", "keypoint_2d_error_px", "in_image_share", "in_image_in_silhouette",
            "hull_holds_filled"]  # fmt: skip
    checked = [r for r in result["rows"] if "keypoint_error_m" in r]
    print_table(checked, cols, title="\nlabel correctness (shard 0 read back)")
    print_targets(result["targets"], "targets (issue 10)")


SUITE = Suite("labels", "label generator: samples/s per preset and process count, kB per sample, label checks",
              LabelsBenchConfig, run, show)  # fmt: skip
