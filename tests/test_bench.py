"""The benchmark framework: structure and values of every suite's result, the CLI, the timing helpers.

Benchmarks are scripts, not timed tests: nothing here compares a time against a threshold; times are only
checked to be finite and positive, and derived numbers to agree with the ones they come from.
"""

import ast
import json
import math
from pathlib import Path

import benchmarks
import pytest
import torch
from benchmarks import runner
from benchmarks.accuracy import AccuracyBenchConfig
from benchmarks.baseline import ChamferFit
from benchmarks.calibrate import CalibrateBenchConfig
from benchmarks.ecm import EcmBenchConfig
from benchmarks.init import InitBenchConfig
from benchmarks.labels import LabelsBenchConfig
from benchmarks.likelihood import STARTS, LikelihoodBenchConfig, roc_auc
from benchmarks.mismatch import MismatchBenchConfig
from benchmarks.model import ModelBenchConfig
from benchmarks.observe import ObserveBenchConfig
from benchmarks.prior import PriorBenchConfig
from benchmarks.refiner import RefinerBenchConfig
from benchmarks.startup import REFERENCE, StartupBenchConfig
from benchmarks.timing import (
    QUICK_TIMING,
    TimingConfig,
    jsonable,
    machine_info,
    measure,
    print_table,
    time_fn,
    write_json,
)
from benchmarks.workloads import RandomFrames, benchmark_frames

from torchhand.cli import main
from torchhand.errors import DeviceError, TorchhandError
from torchhand.hand.model import HandModel
from torchhand.layout import JOINTS

from .conftest import random_poses

MACHINE_KEYS = ("torchhand", "commit", "python", "torch", "kornia", "pytorch_kinematics", "cores", "torch_threads")


def _strict_json(path: Path) -> dict:
    """Parse ``path`` rejecting NaN / Infinity (``write_json`` writes strict JSON)."""

    def bad(c):
        raise AssertionError(f"non-finite number {c} in {path}")

    return json.loads(path.read_text(), parse_constant=bad)


def _times(rows, keys):
    """Every ``key`` of every row is a finite positive number."""
    assert rows
    for r in rows:
        for k in keys:
            v = r[k]
            assert isinstance(v, (int, float)) and math.isfinite(v) and v > 0, (k, r)


def _check_suite_record(res: dict, name: str) -> None:
    cal = res["calibration_ms"]
    assert cal["before"] > 0 and cal["after"] > 0 and cal["ratio"] == pytest.approx(cal["after"] / cal["before"])
    assert res["wall_s"] > 0 and isinstance(res["config"], dict) and res["config"]["device"] == "cpu", name


# ---------------------------------------------------------------------------------------------- runs
@pytest.fixture(scope="module")
def default_run(tmp_path_factory):
    """``torchhand bench --quick`` (no --suite), in-process: exit code, JSON, output folder."""
    out = tmp_path_factory.mktemp("bench")
    rc = main(["bench", "--quick", "--out", str(out), "--threads", "1"])
    return rc, _strict_json(out / "bench_cpu.json"), out


TINY_TIMING = TimingConfig(budget_s=0.05, min_repeats=1, max_repeats=2)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """The suites and workloads the default run leaves out, at tiny settings, through ``run_suites``."""
    out = tmp_path_factory.mktemp("suites")
    common = {"timing": TINY_TIMING, "quick": True, "out_dir": str(out)}
    configs = {
        "model": ModelBenchConfig(batches=(1, 4), **common),
        "observe": ObserveBenchConfig(cameras=3, resolution=64, pipeline_batches=(1, 2), pipeline_grid=16,
                                      carve_batches=(1, 2), carve_grids=(16, 24), **common),
        "ecm": EcmBenchConfig(workloads=("sequences",), sequences=2, sequence_frames=2, sequence_voxel_size=0.006,
                              sequence_timing=TINY_TIMING, **common),
        "accuracy": AccuracyBenchConfig(frames=3, voxel_size=0.005, hull_cameras=(4,), basin_trials=2,
                                        basin_scales=(0.5,), **common),
        "startup": StartupBenchConfig(repeats=1, warmup=0, commands=("import torchhand",), probe_modules=False,
                                      **common),
        "prior": PriorBenchConfig(samples=200, bins=10, **common),
        "labels": LabelsBenchConfig.for_device("cpu", quick=True, timing=TINY_TIMING, out_dir=str(out)),
        "init": InitBenchConfig(frames=2, batch=2, voxel_size=0.006, hull_cameras=3, speed_repeats=1, seq_frames=3,
                                random_motions=0, corrupt=(1, 1), side_frames=1, basin_frames=1,
                                basin_angles=(0.0, 180.0), **common),
        "refiner": RefinerBenchConfig(batch=2, step_batch=2, mode_batch=1, rounds=1, compile_step=False, **common),
        "calibrate": CalibrateBenchConfig(hands=1, motion_frames=4, frames=2, voxel_size=0.005, rounds=1,
                                          shape_iters=3, occupancy_iters=3, **common),
        "mismatch": MismatchBenchConfig.for_device("cpu", quick=True, timing=TINY_TIMING, out_dir=str(out)),
        "likelihood": LikelihoodBenchConfig(frames=2, voxel_sizes=(0.006,), hull_voxel_sizes=(), clutter=(0.1,),
                                            random_hands=1, densities=("diffuse",), **common),
    }  # fmt: skip
    path = out / "all.json"
    runner.run_suites(configs, json_path=path, threads=1, show=False)
    return _strict_json(path), out


def test_calibrate_suite(tiny_run):
    c = tiny_run[0]["suites"]["calibrate"]
    (row,) = c["rows"]
    assert row["frames"] == 2 and row["track_ratio"] == pytest.approx(row["track_calibrated_mm"] / row["track_true_mm"])
    assert all(math.isfinite(row[k]) and row[k] >= 0 for k in ("length_max_mm", "radius_max_mm", "track_true_mm"))
    assert set(c["targets"]) == {"length_max_mm<2", "radius_max_mm<1", "track_ratio<1.2"}


def test_mismatch_suite(tiny_run):
    m = tiny_run[0]["suites"]["mismatch"]
    fits = {(r["data"], r["hand"], r["fit"]) for r in m["rows"]}
    assert ("fist hull 8 cams", "default", "hull-aware + low-lag") in fits
    assert ("realistic hull 8 cams", "calibrated", "optimum") in fits
    assert ("realistic solid", "true", "today") in fits and ("fist solid", "default", "hull-aware") not in fits
    assert all(math.isfinite(r["mean_mm"]) and r["max_mm"] >= r["mean_mm"] >= 0 for r in m["rows"])
    assert len(m["calibration"]) == 2 and len(m["targets"]) == 6


def test_default_run_keeps_carving_tracking_and_baseline(default_run):
    rc, res, out = default_run
    assert rc == 0
    assert res["suites_run"] == ["observe", "ecm", "baseline"] and res["quick"] is True and res["device"] == "cpu"
    obs, ecm, base = (res["suites"][n] for n in res["suites_run"])
    assert "pipeline" not in obs and "sequences" not in ecm  # only what `torchhand bench` always ran
    for name in res["suites_run"]:
        _check_suite_record(res["suites"][name], name)
    assert [r["batch"] for r in obs["carving"]] == [1, 8]
    _times(obs["carving"], ["ms_per_frame", "frames_per_s", "call_ms", "occupied_per_frame"])
    for r in obs["carving"]:
        assert r["frames_per_s"] == pytest.approx(1e3 / r["ms_per_frame"])
        assert r["call_ms"] == pytest.approx(r["ms_per_frame"] * r["batch"])
        assert r["occupied_per_frame"] < r["voxels_per_frame"] == 32**3
    _times(ecm["tracking"], ["ms_per_frame", "frames_per_s", "iterations_mean", "voxels_per_frame"])
    assert {r["method"] for r in ecm["tracking"]} == {"exact", "paper"}
    for r in ecm["tracking"]:
        if r["method"] == "exact":
            assert r["kp_err_mm"] < 3.0 and r["kp_err_mm"] < r["init_err_mm"]
    side = ecm["tracking_side_by_side"]  # quick: exact at batches 1 and 8, paper at 1, both at 5 mm
    assert [(r["voxel_size_mm"], r["batch"]) for r in side] == [(5.0, 1)]
    exact, paper = (
        next(r for r in ecm["tracking"] if r["method"] == m and r["batch"] == 1) for m in ("exact", "paper")
    )
    assert side[0]["paper/exact"] == pytest.approx(paper["ms_per_frame"] / exact["ms_per_frame"])
    assert ecm["targets"]["5_batch64_ge_300fps"] is None and ecm["targets"]["5_gpu_ge_50000fps"].startswith("not")
    assert base["plot"] == str(out / "bench_cpu_baseline.png") and Path(base["plot"]).stat().st_size > 1000


def test_default_run_records_the_machine(default_run):
    _, res, _ = default_run
    m = res["machine"]
    for k in MACHINE_KEYS:
        assert m[k] not in (None, ""), k
    assert m["torch"] == torch.__version__ and m["torch_threads"] == 1  # the run's --threads, restored after
    assert isinstance(m["cores"], int) and 1 <= m["cores_usable"] <= m["cores"]
    assert m["device"] == "cpu" and isinstance(m["dirty"], (bool, type(None)))


def test_default_run_baseline(default_run):
    b = default_run[1]["suites"]["baseline"]
    assert b["target_mm"] >= 2.0 and b["target_mm"] >= 1.1 * b["ecm"]["final_kp_err_mm"] - 1e-9
    assert b["ecm"]["time_to_target_s"] > 0 and b["ecm"]["final_kp_err_mm"] < 3.0
    adam = b["adam"]
    if adam["target_reached"]:
        assert adam["status"] == "reached" and adam["time_to_target_s"] > 0
    else:
        assert adam["status"] == "not reached" and adam["time_to_target_s"] is None
    assert 1 <= adam["steps"] <= 60 and adam["ms_per_step"] > 0  # quick budget: 60 steps
    run = b["adam_runs"][0]
    times = [c["time_s"] for c in run["curve"]]
    assert times == sorted(times) and run["curve"][0]["kp_err_mm"] == pytest.approx(b["init_err_mm"])
    assert sum(r["target"] for r in b["table"]) == 1
    curve = b["ecm"]["curve"]
    assert [c["max_iters"] for c in curve] == [0, 2, 30] and curve[-1]["kp_err_mm"] < curve[0]["kp_err_mm"]


def test_every_suite_writes_its_record(tiny_run):
    res, _ = tiny_run
    assert list(res["suites"]) == res["suites_run"] == [n for n in runner.SUITES if n != "baseline"]
    for name, r in res["suites"].items():
        _check_suite_record(r, name)
    assert all(res["machine"][k] not in (None, "") for k in MACHINE_KEYS)


def test_model_suite(tiny_run):
    m = tiny_run[0]["suites"]["model"]
    assert [r["batch"] for r in m["rows"]] == [1, 4]
    _times(m["rows"], ["keypoints_ms", "kp+jacobian_ms", "fit_keypoints_ms", "repeats", "ik_iters_mean"])
    for r in m["rows"]:
        assert r["ik_frac_below_0.5mm"] == 1.0 and r["ik_err_mm_median"] < 0.1  # IK of reachable targets
    assert set(m["targets"].values()) == {None}  # stated for 1024 poses, not run here


def test_observe_suite(tiny_run):
    o = tiny_run[0]["suites"]["observe"]
    tasks = [r["task"] for r in o["pipeline"]]
    assert tasks == ["project_grid"] + ["render", "carve(dilate=0)", "carve(dilate=1)"] * 2
    _times(o["pipeline"], ["ms_per_frame", "ms_per_frame_min", "call_ms", "repeats"])
    assert [(r["grid"], r["batch"]) for r in o["carving"]] == [(16, 1), (16, 2), (24, 1), (24, 2)]
    for r in o["carving"]:
        assert 0 < r["occupied_per_frame"] < r["voxels_per_frame"] == r["grid"] ** 3
        assert r["ms_per_frame_min"] <= r["ms_per_frame"]


def test_ecm_suite(tiny_run):
    e = tiny_run[0]["suites"]["ecm"]
    assert "tracking" not in e
    assert [(r["method"], r["sequences"]) for r in e["sequences"]] == [("exact", 2), ("exact", 1), ("paper", 2),
                                                                       ("paper", 1)]  # fmt: skip
    _times(e["sequences"], ["frames_per_s", "ms_per_frame", "iterations", "voxels_per_frame"])
    for r in e["sequences"]:
        assert r["frames"] == 2 * r["sequences"] and r["kp_mean_mm"] < 6.0
        assert r["speedup_vs_paper"] == pytest.approx(e["paper_seconds_per_frame"] / (r["ms_per_frame"] * 1e-3))
    assert [r["sequences"] for r in e["sequences_side_by_side"]] == [2, 1]
    assert e["targets"]["5_batch64_ge_300fps"] is None and isinstance(e["targets"]["5_single_le_20ms"], bool)


def test_accuracy_suite(tiny_run):
    a, out = tiny_run[0]["suites"]["accuracy"], tiny_run[1]
    exact = next(r for r in a["wave_cylinders"] if r["method"] == "exact")
    assert exact["kp_mean_mm"] < 2.0 and exact["kp_mean_mm"] <= exact["kp_worst_frame_mm"] < 5.0
    assert exact["angle_mean_deg"] < 3.0 and exact["static_drift_deg"] >= 0
    for r in a["wave_hull"]:
        assert 0.2 < r["hull_iou"] <= 1 and r["hull_contains"] > 0.95 and r["kp_mean_mm"] < 15.0
    rows = a["wave_outliers_wrist"]
    assert {(r["method"], r["outlier_component"]) for r in rows} == {(m, o) for m in ("exact", "paper")
                                                                     for o in (True, False)}  # fmt: skip
    for r in a["basin"]["rows"]:
        assert 0 <= r["success_rate"] <= 1 and r["max_joint_deg"] == pytest.approx(20 * r["scale"])
    assert a["targets"]["2_hull8_mean_le_5mm"] is None  # no 8-camera rig in this run
    assert all(v is None or isinstance(v, bool) for v in a["targets"].values())
    assert a["basin_plot"] == str(out / "bench_cpu_basin.png") and Path(a["basin_plot"]).stat().st_size > 1000


def test_startup_suite(tiny_run):
    s = tiny_run[0]["suites"]["startup"]
    rows = {r["command"]: r for r in s["rows"]}
    assert list(rows) == [REFERENCE, "import torchhand"] and s["repeats"] == 1
    _times(s["rows"], ["median_s", "min_s", "max_s", "ratio_to_torch"])
    assert rows[REFERENCE]["minus_torch_s"] == 0 and rows[REFERENCE]["ratio_to_torch"] == 1
    r = rows["import torchhand"]
    assert r["minus_torch_s"] == pytest.approx(r["times_s"][0] - rows[REFERENCE]["times_s"][0])
    assert list(s["targets"]) == ["import torchhand - import torch <= 1 s"]
    assert s["passed"] == all(s["targets"].values()) and s["heavy_modules_loaded"] == {}


def test_labels_suite(tiny_run):
    s = tiny_run[0]["suites"]["labels"]
    _check_suite_record(s, "labels")
    rows = {r["preset"]: r for r in s["rows"]}
    assert list(rows) == ["voxels", "multiview"] and [r["samples"] for r in rows.values()] == [16, 8]
    for r in rows.values():
        assert r["samples_per_s"] == pytest.approx(r["samples"] / r["seconds"]) and 0 < r["kB_per_sample"] < 200
        assert r["keypoint_error_m"] < 1e-5  # the stored keypoints are the model's
    mv = rows["multiview"]
    assert mv["keypoint_2d_error_px"] < 1e-2 and mv["in_image_in_silhouette"] >= 0.98
    assert mv["hull_holds_filled"] >= 0.99
    assert all(v == "not judged (quick settings)" for v in s["targets"].values()) and len(s["targets"]) == 5


def test_init_suite(tiny_run):
    res, out = tiny_run
    s = res["suites"]["init"]
    assert [r["voxels"] for r in s["single"]] == ["solids", "hull3"]
    assert all(0 <= r["success_rate"] <= 1 for r in s["single"])
    assert [r["batch"] for r in s["speed"]] == [1, 2] and all(r["frames_per_s"] > 0 for r in s["speed"])
    assert {r["voxels"] for r in s["sequences"]} == {"solids", "hull3"}
    assert [r["recover"] for r in s["recovery"]] == [True, False]
    assert [r["true_side"] for r in s["side"]] == ["right", "left"]
    assert [r["start_rot_err_deg"] for r in s["basin"]] == [0.0, 180.0]
    assert (out / "bench_cpu_init_basin.png").stat().st_size > 0 and len(s["targets"]) == 8


def test_prior_suite(tiny_run):
    s, out = tiny_run[0]["suites"]["prior"], tiny_run[1]
    rows = {r["sampler"]: r for r in s["rows"]}
    assert list(rows) == ["prior", "uniform"] and all(r["samples"] == 200 for r in rows.values())
    assert rows["prior"]["frac_overlap_gt_2mm"] < rows["uniform"]["frac_overlap_gt_2mm"]
    (sampling,) = s["sampling"]
    assert sampling["samples_per_s"] > 0 and 0 <= sampling["rejection_rate"] < 1 and sampling["rounds"] >= 1
    assert s["plot"] == str(out / "bench_cpu_prior_joints.png") and Path(s["plot"]).stat().st_size > 1000
    assert list(s["targets"]) == ["prior_frac_overlap_gt_2mm<0.01"]


def test_refiner_suite(tiny_run):
    s = tiny_run[0]["suites"]["refiner"]
    (eager,) = s["throughput"]
    assert eager["mode"] == "eager" and eager["batch"] == 2 and eager["frames_per_s"] > 0
    assert 0 <= eager["converged"] <= 1 and eager["mean_err_mm"] > 0
    (step,) = s["ecm_step"]
    assert step["eager_ms"] > 0 and step["speedup"] is None
    modes = [r["mode"] for r in s["backward"]]
    assert modes == ["none", "implicit", "implicit hessian=gauss-newton", "unroll unroll_steps=1",
                     "unroll unroll_steps=3"]  # fmt: skip
    mem = {r["mode"]: r["graph_bytes_per_frame"] for r in s["backward"]}
    assert mem["none"] == 0 and mem["unroll unroll_steps=3"] > mem["unroll unroll_steps=1"] > 0 and mem["implicit"] > 0
    assert s["gauss_newton_gradient_error"]["median"] >= 0
    assert list(s["targets"].values()) == ["not measured (compile_step=False)"]


LIKELIHOOD_TARGETS = {
    "ranking filled>=0.99",
    "ranking hull>=0.95",
    "background within 0.05 filled>=0.95",
    "background within 0.05 hull>=0.95",
    "forearm median_mm<=2",
    "forearm max_mm<=4",
    "quality auc filled>=0.99",
    "quality auc hull>=0.97",
    "lost detected filled>=0.95",
    "lost false alarms filled<=0.02",
    "lost detected hull>=0.95",
    "lost false alarms hull<=0.02",
}
SHARES = ("background_within", "ranking", "quality_auc", "lost_detected", "lost_false_alarms")


def _check_likelihood_scores(r: dict, frames: int) -> None:
    """One row's (or pooled entry's) numbers are finite and in range; shares in [0, 1] or None (nothing to judge)."""
    assert 0 <= r["truth_median_mm"] <= r["truth_max_mm"] and math.isfinite(r["truth_max_mm"]), r
    assert 0 <= r["share_median"] < 1 and 0 <= r["background_median"] <= 1, r
    assert 0 <= r["far_pairs"] <= frames * (len(STARTS) - 1) and r["good_fits"] + r["bad_fits"] <= frames * len(STARTS)
    for k in SHARES:
        assert r[k] is None or 0 <= r[k] <= 1, (k, r)
    assert (r["ranking"] is None) == (r["far_pairs"] == 0)
    assert (r["quality_auc"] is None) == (r["good_fits"] == 0 or r["bad_fits"] == 0)


def test_likelihood_suite(tiny_run):
    s = tiny_run[0]["suites"]["likelihood"]
    assert [r["data"] for r in s["rows"]] == ["filled 6 mm clean", "filled 6 mm 10%", "filled 6 mm forearm",
                                              "random hands 4 mm clean"]  # fmt: skip
    for r in s["rows"]:
        _check_likelihood_scores(r, 2)
    assert [(p["kind"], p["data_sets"]) for p in s["summary"]] == [("filled", 4)]
    assert set(s["targets"]["diffuse"]) == LIKELIHOOD_TARGETS


def test_roc_auc_is_the_pairwise_share():
    g = torch.Generator().manual_seed(0)
    pos, neg = torch.randint(0, 6, (40,), generator=g).double(), torch.randint(0, 5, (30,), generator=g).double()
    naive = (pos[:, None] > neg).double().mean() + 0.5 * (pos[:, None] == neg).double().mean()  # ties count half
    assert roc_auc(pos, neg) == pytest.approx(float(naive))
    assert roc_auc([2.0, 3.0], [1.0]) == 1.0 and roc_auc([1.0], [2.0, 3.0]) == 0.0 and roc_auc([1.0], [1.0]) == 0.5
    assert roc_auc([], [1.0]) is None and roc_auc([1.0], []) is None


@pytest.mark.slow
def test_likelihood_suite_quick_from_the_cli(tmp_path, capsys):
    assert main(["bench", "--suite", "likelihood", "--quick", "--out", str(tmp_path), "--threads", "1"]) == 0
    res = _strict_json(tmp_path / "bench_likelihood_cpu.json")
    s = res["suites"]["likelihood"]
    _check_suite_record(s, "likelihood")
    assert res["quick"] is True and set(s) == {"config", "calibration_ms", "wall_s", "rows", "summary", "targets",
                                               "starts"}  # fmt: skip
    cfg = s["config"]
    assert cfg["frames"] == 4 and cfg["densities"] == ["diffuse"] and cfg["hull_voxel_sizes"] == []
    assert s["starts"] == list(STARTS)
    names = [f"filled 6 mm {c}" for c in ("clean", "5%", "10%", "20%", "forearm")] + ["random hands 4 mm clean"]
    assert [r["data"] for r in s["rows"]] == names and {r["density"] for r in s["rows"]} == {"diffuse"}
    for r in s["rows"]:
        _check_likelihood_scores(r, 4)
        assert r["kind"] == "filled" and r["frames"] == 4 and r["voxels"] > 0 and r["fit_s"] > 0
        assert r["ms_per_fit"] == pytest.approx(r["fit_s"] * 1e3 / (4 * len(STARTS)))
        if r["clutter"].endswith("%"):  # the clutter share is the one asked for
            assert r["share_median"] == pytest.approx(float(r["clutter"][:-1]) / 100, abs=0.005)
        elif r["clutter"] == "clean":
            assert r["share_median"] == 0
        else:
            assert 0 < r["share_median"] < 1  # the forearm's voxels
    (pooled,) = s["summary"]
    assert pooled["kind"] == "filled" and pooled["data_sets"] == 6
    _check_likelihood_scores(pooled, 6 * 4)
    assert 0 <= pooled["forearm_median_mm"] <= pooled["forearm_max_mm"]
    targets = s["targets"]["diffuse"]
    assert set(targets) == LIKELIHOOD_TARGETS and all(v in (True, False, None) for v in targets.values())
    assert all(v is None for k, v in targets.items() if " hull" in k)  # quick: no hulls
    assert all(v is not None for k, v in targets.items() if "filled" in k or "forearm" in k)
    out = capsys.readouterr().out
    assert "fits started at the truth" in out and "targets (issue 20), density 'diffuse'" in out


@pytest.mark.slow
def test_startup_suite_from_the_cli(tmp_path, capsys):
    assert main(["bench", "--suite", "startup", "--quick", "--out", str(tmp_path)]) == 0
    s = _strict_json(tmp_path / "bench_startup_cpu.json")["suites"]["startup"]
    assert [r["command"] for r in s["rows"]][:4] == ["python -c pass", REFERENCE, "import torchhand",
                                                    "python -m torchhand --help"]  # fmt: skip
    assert all(len(r["times_s"]) == 3 for r in s["rows"])
    assert set(s["heavy_modules_loaded"]) == {"import torchhand", "torchhand --help"}
    assert "minus_torch_s" in capsys.readouterr().out


# ---------------------------------------------------------------------------------------------- CLI
def test_parse_suites():
    assert runner.parse_suites(None) is None
    assert runner.parse_suites("ecm, model,ecm") == ("ecm", "model")
    assert runner.parse_suites("all") == tuple(runner.SUITES)
    for bad in ("", " , ", "model,nope"):
        with pytest.raises(TorchhandError):
            runner.parse_suites(bad)


@pytest.mark.parametrize("args", [["--suite", "nope"], ["--suite", ","], ["--suite", "model", "--device", "tpu"]])
def test_bad_bench_arguments_give_one_line_errors(args, capsys, tmp_path):
    assert main(["bench", *args, "--out", str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert err.startswith("torchhand bench: error:") and err.count("\n") == 1
    assert not list(tmp_path.iterdir())


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the error without CUDA")
def test_cuda_without_cuda_is_a_one_line_error(capsys):
    assert main(["bench", "--quick", "--device", "cuda"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("torchhand bench: error:") and "CUDA" in err and err.count("\n") == 1


def test_help_names_every_suite(capsys):
    with pytest.raises(SystemExit):
        main(["bench", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "among " + ", ".join(runner.SUITES) + ", or 'all'" in text


def test_plans_and_paths():
    plan = runner.suite_configs(None, quick=True)
    assert list(plan) == list(runner.DEFAULT_RUN)
    assert plan["observe"].workloads == ("carving",) and plan["ecm"].workloads == ("tracking",)
    assert all(c.quick and c.timing == QUICK_TIMING for c in plan.values())
    full = runner.suite_configs(("ecm",))["ecm"]
    assert full.workloads == ("tracking", "sequences") and full.sequences == 64 and not full.quick
    assert runner.default_json_path(None, "cpu", "o") == Path("o/bench_cpu.json")
    assert runner.default_json_path(("model", "ecm"), "cpu", "o") == Path("o/bench_model-ecm_cpu.json")
    assert runner.default_json_path(tuple(runner.SUITES), "cpu", "o") == Path("o/bench_all_cpu.json")
    assert benchmarks.SUITES is runner.SUITES  # lazy package export


def test_bad_settings_raise_typed_errors():
    bad = [
        lambda: EcmBenchConfig(track_batches=(0,)),
        lambda: EcmBenchConfig(voxel_sizes=(-0.003,)),
        lambda: ObserveBenchConfig(workloads=("nope",)),
        lambda: ModelBenchConfig(batches=(1.5,)),
        lambda: AccuracyBenchConfig(frames=2),
        lambda: StartupBenchConfig(commands=("import numpy",)),
        lambda: TimingConfig(min_repeats=3, max_repeats=2),
        lambda: runner.run_suites({"model": EcmBenchConfig()}),
        lambda: runner.run_suites({}),
    ]
    for make in bad:
        with pytest.raises(TorchhandError):
            make()
    with pytest.raises(DeviceError):
        ModelBenchConfig.for_device("tpu")


# ---------------------------------------------------------------------------------------------- method
def test_measure_warms_up_and_fits_repeats_to_the_budget():
    calls = []

    def fn():
        calls.append(1)
        return len(calls)

    out, t = measure(fn, "cpu", TimingConfig(budget_s=10.0, min_repeats=2, max_repeats=4, warmup=2))
    assert out == 1 and t["repeats"] == 4 and len(calls) == 2 + 4  # a fast fn gets max_repeats
    assert 0 < t["min"] <= t["median"] <= t["max"] and t["iqr"] >= 0
    calls.clear()
    t = time_fn(fn, repeats=3, warmup=1)
    assert len(calls) == 4 and t["repeats"] == 3


def test_json_is_strict_and_atomic(tmp_path):
    path = tmp_path / "sub" / "r.json"
    payload = {"a": float("nan"), "b": (1, torch.tensor([2.0, float("inf")])), "c": torch.float32}
    assert jsonable(payload) == {"a": None, "b": [1, [2.0, None]], "c": "torch.float32"}
    write_json(path, payload)
    data = _strict_json(path)
    assert data["a"] is None and data["machine"]["torch"] == torch.__version__
    assert [p.name for p in path.parent.iterdir()] == ["r.json"]  # no temporary file left


def test_print_table(capsys):
    print_table([{"a": 1.23456, "b": None}, {"a": 2, "b": "x"}], ["a", "b"], title="T")
    assert capsys.readouterr().out.splitlines() == ["T", "a      b", "-----  -", "1.235  -", "2      x"]


def test_machine_info_for_demo_and_eval():
    m = machine_info("cpu")
    assert m["device"] == "cpu" and m["python"].count(".") == 2 and m["kornia"] and m["pytorch_kinematics"]


def test_no_pyplot_in_bench():
    """Figures go through torchhand.viz (an Agg canvas): no pyplot, no backend switch (private names: test_package)."""
    for path in Path(benchmarks.__file__).parent.glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom):
                assert "pyplot" not in (node.module or "") and all("pyplot" not in a.name for a in node.names)
            elif isinstance(node, ast.Import):
                assert not any("pyplot" in a.name for a in node.names), path.name
            elif isinstance(node, ast.Attribute) and node.attr == "use":
                assert getattr(node.value, "id", None) != "matplotlib", path.name


# ---------------------------------------------------------------------------------------------- workloads
def test_chamfer_points_follow_the_model(model32):
    """Fast path (chain FK + palm transform) == reference (the model's segment frames); rest pose round trip."""
    fit = ChamferFit(model32, voxel_size=0.004)
    pose = model32.clamp(random_poses(model32, 3, seed=4))
    T = model32.segment_frames(pose)[:, fit.segment]
    ref = (T[..., :3, :3] @ fit.points_local[..., None]).squeeze(-1) + T[..., :3, 3]
    assert torch.allclose(fit.posed(pose), ref, atol=1e-5)
    idx = torch.tensor([0, 5, 7])
    assert torch.allclose(fit.posed(pose, idx), ref[:, idx], atol=1e-5)


def test_chamfer_loss_is_lowest_near_the_truth():
    model = HandModel(dtype=torch.float64)
    fr = benchmark_frames(model, 2, 0.005, seed=1)
    fit = ChamferFit(model, voxel_size=0.004)
    # the same samples at both poses; sparse samples put a floor of a few mm under the loss
    at_truth = fit.loss(fr.truth, fr.points, fr.mask, 1000, torch.Generator().manual_seed(0))
    at_init = fit.loss(fr.init, fr.points, fr.mask, 1000, torch.Generator().manual_seed(0))
    assert (at_truth < at_init).all()
    pose = fr.init.clone().requires_grad_(True)
    fit.loss(pose, fr.points, fr.mask, 200, torch.Generator().manual_seed(1)).sum().backward()
    assert torch.isfinite(pose.grad).all() and pose.grad.abs().sum() > 0


def test_frames_are_seeded_and_perturbed():
    model = HandModel()
    a = benchmark_frames(model, 3, 0.005, seed=2)
    b = RandomFrames(seed=2).make(model, 3, 0.004)
    assert torch.equal(a.truth, b.truth) and torch.equal(a.init, b.init)
    assert a.points.shape[1] < b.points.shape[1]  # finer voxels, more of them
    assert ((a.init - a.truth)[:, JOINTS].abs().amax(-1) > 0.05).all()
    assert ((a.init >= model.lower) & (a.init <= model.upper)).all()
