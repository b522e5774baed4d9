"""Benchmark of the observation pipeline: silhouette rendering and shape-from-silhouette carving.

Method (after kornia's benchmarks/README.md): public API only; inputs built once on the CPU with a fixed seed and
moved to the device; ``--warmup`` untimed calls, then ``--repeats`` timed calls, each bracketed by
``torch.cuda.synchronize()`` on CUDA; reported as the median (and min / max) in milliseconds per frame, for a
sweep of batch sizes. The machine, torch / kornia versions and the commit are recorded with ``--json PATH``, with a
calibration time (one fixed elementwise op, before and after) that exposes a machine slowed down by its neighbours.

Workloads:
- render: 8 cameras x 256 x 256 silhouettes per frame of 19 cylinders in a hand-sized layout (4 palm, 5 x 3
  finger segments, randomly jittered per frame), :func:`torchhand.observe.render.render_silhouettes`.
- carve: a 64^3 grid (0.25 m cube) from those 8 silhouettes, :func:`torchhand.observe.sfs.carve` with the grid's
  projection cached (the steady state of a fixed rig and grid); ``project_grid`` (once per rig and grid) is
  timed separately.

Usage: ``python scripts/bench_observations.py [--batch 1 8 32] [--repeats 7] [--device cpu] [--json out.json]``
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import time
from functools import partial

import kornia
import torch

import torchhand
from torchhand.observe.cameras import default_rig
from torchhand.observe.grid import Grid
from torchhand.observe.render import render_silhouettes
from torchhand.observe.sfs import carve, project_grid


def hand_layout(batch: int, seed: int = 0, dtype: torch.dtype = torch.float32):
    """A hand-sized set of 19 cylinders, ``start, end (B, 19, 3)`` and ``radius (19,)``, centred on the origin."""
    starts, ends, radii = [], [], []
    for i in range(4):  # palm: four parallel cylinders, 8 cm long
        x = -0.04 + 0.027 * i
        starts.append([x, -0.08, 0.0])
        ends.append([x, 0.0, 0.0])
        radii.append(0.013)
    for f in range(5):  # fingers: three segments each, slightly flexed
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


def _time(fn, device: torch.device, warmup: int, repeats: int) -> list[float]:
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    for _ in range(warmup):
        fn()
    sync()
    times = []
    for _ in range(repeats):
        sync()
        t0 = time.perf_counter()
        fn()
        sync()
        times.append((time.perf_counter() - t0) * 1e3)
    return times


def _calibration_ms(device: torch.device) -> float:
    """Median time of a fixed elementwise op on 2^19 floats: flags a slowed-down (shared, throttled) machine."""
    x = torch.rand(1 << 19, device=device)
    return statistics.median(_time(lambda: x * x + x, device, 3, 15))


def _commit() -> str | None:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5, cwd=os.path.dirname(__file__)
        )
        return out.stdout.strip() or None if out.returncode == 0 else None
    except (OSError, subprocess.SubprocessError):
        return None


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--batch", type=int, nargs="+", default=[1, 8, 32])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--resolution", type=int, default=256)
    parser.add_argument("--cameras", type=int, default=8)
    parser.add_argument("--grid", type=int, default=64)
    parser.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    parser.add_argument("--json", dest="json_path", default=None)
    args = parser.parse_args(argv)

    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    cams = default_rig(args.cameras, resolution=args.resolution).to(device)
    grid = Grid.from_box([-0.125] * 3, [0.125] * 3, 0.25 / args.grid)
    rows = []

    def record(task: str, batch: int, fn) -> None:
        t = _time(fn, device, args.warmup, args.repeats)
        med = statistics.median(t)
        rows.append(
            {
                "task": task,
                "batch": batch,
                "median_ms": med,
                "min_ms": min(t),
                "max_ms": max(t),
                "ms_per_frame": med / batch,
                "min_ms_per_frame": min(t) / batch,
            }
        )

    calibration_before = _calibration_ms(device)
    record("project_grid", 1, partial(project_grid, cams, grid))
    for b in args.batch:
        start, end, radius = (x.to(device) for x in hand_layout(b))
        record("render", b, partial(render_silhouettes, start, end, radius, cams))
        sil = render_silhouettes(start, end, radius, cams)
        proj = project_grid(cams, grid)  # projected once: the steady state of a fixed rig and grid
        for dil in (0, 1):
            record(f"carve(dilate={dil})", b, partial(carve, sil, cams, grid, dilate=dil, projection=proj))

    info = {
        "machine": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "device": str(device) if device.type != "cuda" else torch.cuda.get_device_name(device),
        "torch": torch.__version__,
        "kornia": kornia.__version__,
        "torchhand": torchhand.__version__,
        "commit": _commit(),
        "cameras": args.cameras,
        "resolution": args.resolution,
        "grid": [args.grid] * 3,
        "cylinders": 19,
        "repeats": args.repeats,
        "warmup": args.warmup,
        "calibration_ms_before_after": [calibration_before, _calibration_ms(device)],
    }
    print(
        f"# {info['device']} | torch {info['torch']} | kornia {info['kornia']} | threads {info['torch_threads']} "
        f"| calibration x*x+x on 2^19 floats: {calibration_before:.3f} ms before, "
        f"{info['calibration_ms_before_after'][1]:.3f} ms after"
    )
    print(f"{'task':<18} {'B':>4} {'median ms':>10} {'min ms':>8} {'max ms':>8} {'ms/frame':>9} {'min/frame':>9}")
    for r in rows:
        print(
            f"{r['task']:<18} {r['batch']:>4} {r['median_ms']:>10.2f} {r['min_ms']:>8.2f} {r['max_ms']:>8.2f} "
            f"{r['ms_per_frame']:>9.2f} {r['min_ms_per_frame']:>9.2f}"
        )
    result = {"info": info, "results": rows}
    if args.json_path:
        with open(args.json_path, "w") as f:
            json.dump(result, f, indent=1)
    return result


if __name__ == "__main__":
    main()
