import json

import pytest
import torch

from torchhand.bench.suite import BenchConfig, ChamferFit, benchmark_frames
from torchhand.cli import main
from torchhand.errors import TorchhandError
from torchhand.hand.model import HandModel

from .conftest import random_poses


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    """One ``torchhand bench --quick`` run, in-process; its exit code, JSON and output folder."""
    out = tmp_path_factory.mktemp("bench")
    path = out / "x.json"
    rc = main(["bench", "--quick", "--json", str(path), "--out", str(out), "--threads", "1"])
    return rc, json.loads(path.read_text()), out


def _positive(rows, keys):
    for r in rows:
        for k in keys:
            assert isinstance(r[k], (int, float)) and r[k] > 0, (k, r)


def test_quick_bench_json_structure(quick_run):
    rc, res, out = quick_run
    assert rc == 0
    assert (out / "bench_cpu_baseline.png").stat().st_size > 0
    m = res["machine"]
    for k in ("commit", "torch", "kornia", "pytorch_kinematics", "python", "cores", "torch_threads"):
        assert k in m
    assert m["torch_threads"] == 1 and torch.get_num_threads() >= 1
    assert res["device"] == "cpu" and res["quick"] is True
    assert all(v > 0 for v in res["calibration_ms_before_after"])
    keys = ["batch", "ms_per_frame", "frames_per_s", "voxels_per_frame"]
    assert [r["batch"] for r in res["carving"]] == [1, 8]
    _positive(res["carving"], keys + ["occupied_per_frame"])
    for r in res["carving"]:
        assert r["frames_per_s"] == pytest.approx(1e3 / r["ms_per_frame"])
    _positive(res["tracking"], keys + ["iterations_mean"])
    assert {r["method"] for r in res["tracking"]} == {"exact", "paper"}


def test_quick_bench_accuracy_and_baseline(quick_run):
    _, res, _ = quick_run
    for r in res["tracking"]:
        if r["method"] == "exact":
            assert r["kp_err_mm"] < 3.0 and r["kp_err_mm"] < r["init_err_mm"]
    b = res["baseline"]
    assert b["target_mm"] >= 2.0 and b["target_mm"] >= 1.1 * b["ecm"]["final_kp_err_mm"] - 1e-9
    assert b["ecm"]["time_to_target_s"] > 0 and b["ecm"]["final_kp_err_mm"] < 3.0
    adam = b["adam"]
    if adam["target_reached"]:
        assert adam["status"] == "reached" and adam["time_to_target_s"] > 0
    else:
        assert adam["status"] == "not reached" and adam["time_to_target_s"] is None
    assert adam["steps"] >= 1 and adam["ms_per_step"] > 0
    run = b["adam_runs"][0]
    times = [c["time_s"] for c in run["curve"]]
    assert times == sorted(times) and run["curve"][0]["kp_err_mm"] == pytest.approx(b["init_err_mm"])
    assert sum(r["target"] for r in b["table"]) == 1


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
    b = benchmark_frames(model, 3, 0.004, seed=2)
    assert torch.equal(a.truth, b.truth) and torch.equal(a.init, b.init)
    assert a.points.shape[1] < b.points.shape[1]  # finer voxels, more of them
    assert ((a.init - a.truth)[:, 6:].abs().amax(-1) > 0.05).all()
    assert ((a.init >= model.lower) & (a.init <= model.upper)).all()


def test_bad_settings_raise_typed_errors(capsys):
    with pytest.raises(TorchhandError):
        BenchConfig(track_batches=(0,))
    with pytest.raises(TorchhandError):
        BenchConfig(voxel_sizes=(-0.003,))
    if not torch.cuda.is_available():
        assert main(["bench", "--quick", "--device", "cuda"]) == 1
        err = capsys.readouterr().err
        assert err.startswith("torchhand bench: error:") and err.count("\n") == 1
