"""Suite ``init``: tracking without a given start (automatic initialisation, failure detection and recovery).

Every number is measured side by side with the ground-truth start. Keypoint error = mean Euclidean distance over
the 21 keypoints (:func:`torchhand.eval.metrics.mean_keypoint_error`). Float32 model, the tracker's default ECM
settings, :class:`~torchhand.estimate.initialization.InitConfig` defaults.

Sections:

1. ``single``: ``frames`` single frames, joints from the pose prior, orientation uniform over SO(3)
   (:meth:`torchhand.hand.prior.PosePrior.sample`), as filled-solid voxels and as ``hull_cameras``-camera visual
   hulls (1 px dilation), at ``voxel_size``: :func:`~torchhand.estimate.initialization.initialize` (batches of
   ``batch``) against :func:`~torchhand.estimate.em.ecm` from the true pose with the final stage's settings
   (the same objective and tolerances; the error of the default tolerances is shown beside it); success = final
   error < ``success_mm``; the median distance between the two fits' keypoints over the successful frames.
2. ``speed``: frames/s of :func:`initialize` at batch 1 and ``batch`` (filled solids; median of ``speed_repeats``
   runs, single runs of the batch).
3. ``sequences``: the wave (first ``seq_frames`` of 50) and ``random_motions`` seeded random motions, solids and
   hulls, tracked with ``init="auto"`` and from the true start, both with ``recover=True``: mean errors, their
   difference, and the frames re-initialised (false re-initialisations: the sequences are clean).
4. ``recovery``: the wave, whose voxels in ``corrupt`` frames are replaced by a filled ball (radius 4.5 cm at
   the hand's centroid) and whose hand is then moved 10 cm: frames after the corruption until the error is back
   below 5 mm, with and without recovery.
5. ``side``: ``side_frames`` frames each of left and right hands (prior poses, uniform orientation, solids):
   ``side="auto"`` right for how many.
6. ``basin``: ``basin_frames`` solids frames per start orientation error (``basin_angles`` degrees, about a random
   axis, the true joints and palm centre): success of ECM (``WIDE_BASIN``) from that start alone, and of
   :func:`initialize` with that start as an extra hypothesis; drawn to ``bench_<device>_init_basin.png``.

Targets (issue 12; reported, not asserted): single-frame success >= 95% (solids), >= 90% (8-camera hulls) with
median difference <= 0.3 mm; <= 1 s per frame; sequences within 0.5 mm of the true start; recovery within 2
frames; no false re-initialisation; side right for >= 99%.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import torch

from benchmarks.suite import Suite, SuiteConfig, check_positive
from benchmarks.timing import check_device, print_table, print_targets, sync, timed_once
from benchmarks.workloads import keypoint_error_mm
from torchhand import so3
from torchhand.estimate.em import WIDE_BASIN, ECMConfig, ecm
from torchhand.estimate.initialization import InitConfig, initialize, mirror_model
from torchhand.estimate.track_config import TrackConfig
from torchhand.estimate.tracker import track
from torchhand.hand import motions
from torchhand.hand.model import HandModel
from torchhand.hand.prior import PosePrior
from torchhand.layout import PALM_R, PALM_T
from torchhand.observe.cameras import default_rig
from torchhand.observe.simulate import SimulationConfig, render_sequence, simulate_voxels, visual_hull
from torchhand.observe.voxels import pad_stack

__all__ = ["InitBenchConfig", "corrupted_wave", "run", "show", "SUITE"]

#: the palm centre of the simulated frames (m)
CENTRE = (0.0, 0.0, 0.3)


@dataclass
class InitBenchConfig(SuiteConfig):
    """Settings of the ``init`` suite (see the module doc for the sections).

    Attributes:
        frames: single frames of section 1 (each voxel kind). batch: frames per :func:`initialize` call.
        voxel_size, hull_cameras, success_mm, seed: the data and the success threshold.
        speed_repeats: timed runs at batch 1 (section 2).
        seq_frames, random_motions: section 3. corrupt: the corrupted frames of section 4 (first, count).
        side_frames: section 5 (each side). basin_frames, basin_angles: section 6.
    """

    frames: int = 500
    batch: int = 16
    voxel_size: float = 0.003
    hull_cameras: int = 8
    success_mm: float = 10.0
    seed: int = 0
    speed_repeats: int = 3
    seq_frames: int = 50
    random_motions: int = 3
    corrupt: tuple[int, int] = (20, 5)
    side_frames: int = 100
    basin_frames: int = 32
    basin_angles: tuple[float, ...] = (0.0, 30.0, 60.0, 90.0, 120.0, 150.0, 180.0)

    QUICK: ClassVar[dict] = {"frames": 4, "batch": 2, "speed_repeats": 1, "seq_frames": 6, "random_motions": 1,
                             "corrupt": (2, 2), "side_frames": 2, "basin_frames": 2, "basin_angles": (0.0, 180.0),
                             "voxel_size": 0.005}  # fmt: skip

    def __post_init__(self) -> None:
        check_positive(
            self,
            ints=("frames", "batch", "hull_cameras", "speed_repeats", "seq_frames", "side_frames", "basin_frames"),
            floats=("voxel_size", "success_mm"),
        )
        if self.seq_frames < 3 or self.seq_frames > 50:
            raise ValueError(f"seq_frames: expected 3 to 50, got {self.seq_frames}")
        if len(self.corrupt) != 2 or self.corrupt[0] < 1 or self.corrupt[1] < 1:
            raise ValueError(f"corrupt: expected (first >= 1, count >= 1), got {self.corrupt}")


def _solids(model: HandModel, poses: torch.Tensor, voxel_size: float):
    pts, mask, _ = simulate_voxels(model, poses, SimulationConfig(voxel_size=voxel_size))
    return pts.to(model.dtype), mask


def _hulls(model: HandModel, poses: torch.Tensor, config: InitBenchConfig, chunk: int = 32):
    """Conservative visual hulls of ``poses (T, 27)`` from a ``hull_cameras`` rig around each pose's palm."""
    pts, masks = [], []
    for i in range(0, poses.shape[0], chunk):
        p = poses[i : i + chunk]
        centre = p[:, PALM_T].mean(0).detach().cpu().double()
        rig = default_rig(config.hull_cameras, center=centre, dtype=model.dtype, device=model.device)
        sil = render_sequence(model, p, rig)
        h, m, _ = visual_hull(sil, rig, config.voxel_size, dilate=1)
        pts += list(h.to(model.dtype))
        masks += list(m)
    return pad_stack(pts, 0.0), pad_stack(masks, False)


def _prior_frames(model: HandModel, n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return PosePrior(model).sample(n, g, translation=list(CENTRE))


def _initialize_batched(model, pts, mask, batch, **kw):
    poses, scores, sides = [], [], []
    for i in range(0, pts.shape[0], batch):
        p, s, info = initialize(model, pts[i : i + batch], mask[i : i + batch], **kw)
        poses.append(p)
        scores.append(s)
        sides += info.side
    return torch.cat(poses), torch.cat(scores), sides


def _single(model: HandModel, config: InitBenchConfig, dev) -> tuple[list[dict], dict]:
    truth = _prior_frames(model, config.frames, config.seed)
    kt = model.keypoints(truth)
    rows, data = [], {}
    for kind in ("solids", f"hull{config.hull_cameras}"):
        pts, mask = _solids(model, truth, config.voxel_size) if kind == "solids" else _hulls(model, truth, config)
        data[kind] = (pts, mask)
        (auto, _, _), sec = timed_once(lambda p=pts, m=mask: _initialize_batched(model, p, m, config.batch), dev)
        # the ground-truth-started fit with the final stage's settings (the same objective and stopping rule), and
        # with the tracker's default tolerances for context
        init_cfg = InitConfig()
        tight = ECMConfig(tol=init_cfg.final_tol, step_tol=init_cfg.final_step_tol)
        ref, _, _ = ecm(model, pts, mask, truth, config=tight)
        ref_default, _, _ = ecm(model, pts, mask, truth)
        err, err_ref = keypoint_error_mm(model, auto, kt), keypoint_error_mm(model, ref, kt)
        ok = err < config.success_mm
        diff = (model.keypoints(auto) - model.keypoints(ref)).norm(dim=-1).mean(-1) * 1e3
        rows.append(
            {
                "voxels": kind,
                "frames": config.frames,
                "mean_voxels": mask.sum(1).float().mean().item(),
                "success_rate": ok.float().mean().item(),
                "gt_start_success_rate": (err_ref < config.success_mm).float().mean().item(),
                "median_err_mm": err.median().item(),
                "gt_start_median_err_mm": err_ref.median().item(),
                "gt_start_default_tol_median_err_mm": keypoint_error_mm(model, ref_default, kt).median().item(),
                "median_diff_to_gt_start_mm": diff[ok].median().item() if bool(ok.any()) else None,
                "s_per_frame": sec / config.frames,
            }
        )
    return rows, data


def _speed(model: HandModel, config: InitBenchConfig, pts, mask, dev) -> list[dict]:
    rows = []
    for b in sorted({1, config.batch}):
        b = min(b, pts.shape[0])
        times = []
        for r in range(config.speed_repeats if b == 1 else 1):
            _, sec = timed_once(lambda i=r, n=b: initialize(model, pts[i : i + n], mask[i : i + n]), dev)
            times.append(sec)
        t = sorted(times)[len(times) // 2]
        rows.append({"batch": b, "s_per_call": t, "frames_per_s": b / t, "s_per_frame": t / b})
    return rows


def _sequences(model: HandModel, config: InitBenchConfig) -> list[torch.Tensor]:
    T = config.seq_frames
    seqs = [motions.wave(model, 50)[:T]]
    for k in range(config.random_motions):
        g = torch.Generator().manual_seed(100 + k)
        seqs.append(motions.random_motion(model, T, generator=g))
    out = []
    for p in seqs:
        p = p.clone()
        p[:, PALM_T] += p.new_tensor(CENTRE)
        out.append(p)
    return out


def _track_error(model, res, truth_kp) -> torch.Tensor:
    return (res.keypoints - truth_kp).norm(dim=-1).mean(-1) * 1e3  # (S, T)


def _sequence_rows(model: HandModel, config: InitBenchConfig) -> list[dict]:
    seqs = _sequences(model, config)
    names = ["wave"] + [f"random{100 + k}" for k in range(config.random_motions)]
    truth = torch.stack(seqs)  # (S, T, 27)
    kp = model.keypoints(truth)
    rows = []
    for kind in ("solids", f"hull{config.hull_cameras}"):
        per = [_solids(model, p, config.voxel_size) if kind == "solids" else _hulls(model, p, config) for p in seqs]
        pts = pad_stack([p for p, _ in per], 0.0, ragged=2)
        mask = pad_stack([m for _, m in per], False, ragged=2)
        recovering = TrackConfig(recover=True)
        auto = track(model, pts, mask, init="auto", config=recovering)
        ref = track(model, pts, mask, init_pose=truth[:, 0], config=recovering)
        e_auto, e_ref = _track_error(model, auto, kp), _track_error(model, ref, kp)
        for s, name in enumerate(names):
            rows.append(
                {
                    "sequence": name,
                    "voxels": kind,
                    "frames": config.seq_frames,
                    "auto_mean_mm": e_auto[s].mean().item(),
                    "gt_start_mean_mm": e_ref[s].mean().item(),
                    "diff_mm": (e_auto[s].mean() - e_ref[s].mean()).item(),
                    "auto_reinitialized": int(auto.reinitialized[s].sum()),
                    "gt_start_reinitialized": int(ref.reinitialized[s].sum()),
                }
            )
    return rows


def corrupted_wave(
    model: HandModel, frames: int, first: int, count: int, voxel_size: float, move: float = 0.10, radius=0.045
):
    """The wave's first ``frames`` frames as filled solids, frames ``first .. first + count - 1`` replaced by a
    filled ball (``radius`` m, at the hand's centroid), the hand moved by ``move`` metres (x) from the frame
    after them on. Returns the true poses ``(T, 27)``, ``points (T, N, 3)`` and ``mask (T, N)``."""
    truth = motions.wave(model, 50)[:frames].clone()
    truth[:, PALM_T] += truth.new_tensor(CENTRE)
    truth[first + count :, 0] += move
    pts, mask = _solids(model, truth, voxel_size)
    c = (pts * mask[..., None]).sum(1) / mask.sum(1, keepdim=True)
    g = torch.arange(-radius, radius + 1e-9, voxel_size, dtype=pts.dtype, device=pts.device)
    ball = torch.stack(torch.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    ball = ball[ball.norm(dim=-1) <= radius]
    frames_pts, frames_mask = list(pts), list(mask)
    for t in range(first, first + count):
        frames_pts[t] = ball + c[t]
        frames_mask[t] = torch.ones(ball.shape[0], dtype=torch.bool, device=pts.device)
    frames_pts = [p[m] for p, m in zip(frames_pts, frames_mask)]
    points = pad_stack(frames_pts, 0.0)
    mask = pad_stack([torch.ones(p.shape[0], dtype=torch.bool, device=pts.device) for p in frames_pts], False)
    return truth, points, mask


def _recovery(model: HandModel, config: InitBenchConfig) -> list[dict]:
    first, count = config.corrupt
    frames = min(50, first + count + max(3, config.seq_frames // 3))
    truth, pts, mask = corrupted_wave(model, frames, first, count, config.voxel_size)
    kp = model.keypoints(truth)
    rows = []
    for recover in (True, False):
        res = track(model, pts[None], mask[None], init_pose=truth[:1], config=TrackConfig(recover=recover))
        err = _track_error(model, res, kp[None])[0]
        after = err[first + count :]
        good = (after < 5.0).nonzero()
        rows.append(
            {
                "recover": recover,
                "corrupted_frames": f"{first}-{first + count - 1}",
                "frames_until_below_5mm": int(good[0]) if good.numel() else None,
                "mean_after_mm": after.mean().item(),
                "clean_before_mean_mm": err[:first].mean().item(),
                "reinitialized_clean": int(res.reinitialized[0, :first].sum()),
                "reinitialized_corrupt_or_after": int(res.reinitialized[0, first:].sum()),
            }
        )
    return rows


def _side(model: HandModel, config: InitBenchConfig) -> list[dict]:
    left = mirror_model(model)
    rows = []
    for hand in (model, left):
        truth = _prior_frames(hand, config.side_frames, config.seed + 7)
        pts, mask = _solids(hand, truth, config.voxel_size)
        base, other = (model, left)
        poses, _, sides = _initialize_batched(base, pts, mask, config.batch, side="auto", other=other)
        right = [s == hand.side for s in sides]
        rows.append(
            {
                "true_side": hand.side,
                "frames": config.side_frames,
                "side_right_rate": sum(right) / len(right),
                "median_err_mm": keypoint_error_mm(hand, poses, hand.keypoints(truth)).median().item(),
            }
        )
    return rows


def _basin(model: HandModel, config: InitBenchConfig, pts, mask, truth) -> tuple[list[dict], dict]:
    n = min(config.basin_frames, truth.shape[0])
    pts, mask, truth = pts[:n], mask[:n], truth[:n]
    kt = model.keypoints(truth)
    g = torch.Generator().manual_seed(config.seed + 11)
    axis = torch.nn.functional.normalize(torch.randn(n, 3, generator=g, dtype=torch.float64), dim=-1)
    rows, curves = [], {"ECM from the start alone (WIDE_BASIN)": [], "multi-start (initialize, start included)": []}
    for deg in config.basin_angles:
        start = truth.clone()
        delta = (axis * math.radians(deg)).to(truth.dtype)
        start[:, PALM_R] = so3.log(so3.exp(truth[:, PALM_R]) @ so3.exp(delta))
        plain, _, _ = ecm(model, pts, mask, start, config=ECMConfig(coarse_to_fine=WIDE_BASIN))
        multi, _, _ = _initialize_batched(model, pts, mask, config.batch, extra=start[:, None])
        sp = (keypoint_error_mm(model, plain, kt) < config.success_mm).float().mean().item()
        sm = (keypoint_error_mm(model, multi, kt) < config.success_mm).float().mean().item()
        curves["ECM from the start alone (WIDE_BASIN)"].append(sp)
        curves["multi-start (initialize, start included)"].append(sm)
        rows.append({"start_rot_err_deg": deg, "frames": n, "ecm_success": sp, "multistart_success": sm})
    return rows, curves


def _targets(out: dict) -> dict:
    single = {r["voxels"]: r for r in out["single"]}
    solids = single.get("solids")
    hull = next((r for k, r in single.items() if k.startswith("hull")), None)
    speed = {r["batch"]: r for r in out["speed"]}
    seq = out["sequences"]
    rec = next((r for r in out["recovery"] if r["recover"]), None)
    side = out["side"]

    def le(x, bound):
        return None if x is None else x <= bound

    return {
        "single_solids_success_ge_95pct": None if solids is None else solids["success_rate"] >= 0.95,
        "single_hull_success_ge_90pct": None if hull is None else hull["success_rate"] >= 0.90,
        "single_median_diff_le_0.3mm": None
        if solids is None or hull is None
        else all(le(r["median_diff_to_gt_start_mm"], 0.3) for r in (solids, hull)),
        "time_le_1s_per_frame_batched": le(min(r["s_per_frame"] for r in speed.values()), 1.0),
        "sequences_auto_within_0.5mm": all(abs(r["diff_mm"]) <= 0.5 for r in seq) if seq else None,
        "recovery_within_2_frames": None
        if rec is None or rec["frames_until_below_5mm"] is None
        else rec["frames_until_below_5mm"] <= 2,
        "no_false_reinitialization": all(r["auto_reinitialized"] == 0 and r["gt_start_reinitialized"] == 0 for r in seq)
        and (rec is None or rec["reinitialized_clean"] == 0),
        "side_auto_ge_99pct": all(r["side_right_rate"] >= 0.99 for r in side) if side else None,
    }


def run(config: InitBenchConfig) -> dict:
    """Sections 1-6 as row lists, the targets, and the basin figure's path (``None`` without ``out_dir``)."""
    dev = check_device(config.device)
    model = HandModel().to(dev)
    out: dict = {"dtype": str(model.dtype).removeprefix("torch."), "init_config": str(InitConfig())}
    out["single"], data = _single(model, config, dev)
    truth = _prior_frames(model, config.frames, config.seed)
    pts, mask = data["solids"]
    out["speed"] = _speed(model, config, pts, mask, dev)
    out["sequences"] = _sequence_rows(model, config)
    out["recovery"] = _recovery(model, config)
    out["side"] = _side(model, config)
    rows, curves = _basin(model, config, pts, mask, truth)
    out["basin"] = rows
    out["basin_plot"] = None
    if config.out_dir is not None:
        from torchhand.eval.plots import plot_success

        path = Path(config.out_dir) / f"bench_{dev.type}_init_basin.png"
        plot_success(
            list(config.basin_angles), curves, path, xlabel="start orientation error (deg)",
            title=f"success (< {config.success_mm:g} mm) of {rows[0]['frames']} single frames (filled solids)",
        )  # fmt: skip
        out["basin_plot"] = str(path)
    sync(dev)
    out["targets"] = _targets(out)
    return out


def show(result: dict) -> None:
    sections = [
        ("single", "1. single frames, prior joints, orientation uniform over SO(3): initialize vs ECM from the truth"),
        ("speed", "2. initialize speed (filled solids)"),
        ("sequences", "3. sequences: track(init='auto') vs the true start, both recover=True"),
        ("recovery", "4. recovery: the wave with corrupted frames (a ball), then the hand moved 10 cm"),
        ("side", "5. side='auto' on left and right hands"),
        ("basin", "6. basin: success against the start's orientation error"),
    ]
    for key, title in sections:
        rows = result[key]
        if rows:
            print_table(rows, list(rows[0]), f"\n{title}")
    if result["basin_plot"]:
        print(f"wrote {result['basin_plot']}")
    print_targets(result["targets"], "targets (issue 12)")


SUITE = Suite("init", "initialisation without a start: single frames, speed, sequences, recovery, side, basin",
              InitBenchConfig, run, show)  # fmt: skip
