"""Benchmark of the hand model (issue #2): keypoints + Jacobian, and batched inverse kinematics.

Usage: python scripts/bench_model.py [--json out/bench_model.json] [--device cpu|cuda]
Targets on the 2-core CPU: keypoints and their Jacobian for 1,024 poses <= 30 ms; fit_keypoints for 1,024
targets <= 1 s. Also reports IK accuracy (fraction of targets fitted to < 0.5 mm mean keypoint error).
"""

from __future__ import annotations

import argparse

import torch

from torchhand.bench.timing import print_table, time_fn, write_json
from torchhand.hand.model import HandModel


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", default="out/bench_model.json")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--repeats", type=int, default=10)
    args = ap.parse_args()
    model = HandModel().to(args.device)
    rows = []
    for B in (1, 64, 1024):
        g = torch.Generator().manual_seed(B)
        pose = model.random_pose(B, generator=g).cpu()
        pose[:, :3] = torch.randn(B, 3, generator=g) * 0.1
        pose[:, 3:6] = torch.randn(B, 3, generator=g) * 0.5
        pose = pose.to(args.device)
        t_kp = time_fn(lambda pose=pose: model.keypoints(pose), args.repeats, device=args.device)
        t_jac = time_fn(lambda pose=pose: model.keypoint_jacobian(pose), args.repeats, device=args.device)
        target = model.keypoints(pose)
        init = model.rest_pose(B)
        init[:, :3] = target.mean(1)
        t_ik = time_fn(
            lambda t=target, i=init: model.fit_keypoints(t, init=i), max(3, args.repeats // 3), 1, args.device
        )
        fit, info = model.fit_keypoints(target, init=init, return_info=True)
        err = (model.keypoints(fit) - target).norm(dim=-1).mean(-1) * 1e3
        rows.append(
            {
                "batch": B,
                "keypoints_ms": t_kp["median"] * 1e3,
                "kp+jacobian_ms": t_jac["median"] * 1e3,
                "fit_keypoints_ms": t_ik["median"] * 1e3,
                "ik_iters_mean": info.iterations.float().mean().item(),
                "ik_frac_below_0.5mm": (err < 0.5).float().mean().item(),
                "ik_err_mm_median": err.median().item(),
            }
        )
    print_table(rows, list(rows[0]), title=f"hand model on {args.device} (float32, medians)")
    big = rows[-1]
    targets = {
        "kp+jacobian_1024_ms<=30": big["kp+jacobian_ms"] <= 30,
        "fit_keypoints_1024_ms<=1000": big["fit_keypoints_ms"] <= 1000,
        "ik_frac_below_0.5mm>=0.95": big["ik_frac_below_0.5mm"] >= 0.95,
    }
    for k, v in targets.items():
        print(f"target {k}: {'met' if v else 'NOT met'}")
    write_json(args.json, {"benchmark": "model", "device": args.device, "rows": rows, "targets": targets})
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
