import csv
import dataclasses
import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import matplotlib.image
import pytest
import torch

from torchhand.cli import main
from torchhand.data.pipeline import simulate_sequence
from torchhand.data.result import read_result
from torchhand.data.sequence import read_sequence, write_sequence
from torchhand.estimate.track_config import TrackConfig
from torchhand.eval import evaluation as evaluate_module
from torchhand.eval.evaluation import EvalConfig, evaluate, input_identity, result_settings
from torchhand.eval.metrics import mean_keypoint_error
from torchhand.hand import motions
from torchhand.observe.simulate import SimulationConfig

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
SIM = SimulationConfig(voxels="cylinders", cameras=2, resolution=64, voxel_size=0.005)


@pytest.fixture(scope="module")
def one_thread():
    """Keep the in-process runs on one thread: this machine is shared with benchmarks."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def data(tmp_path_factory, model32):
    d = tmp_path_factory.mktemp("sequences")
    write_sequence(d / "a_wave.h5", simulate_sequence(model32, motions.wave(model32, 50)[:6], SIM))
    rnd = simulate_sequence(model32, motions.random_motion(model32, 5, seed=1), SIM)
    write_sequence(d / "b_random.h5", rnd)
    write_sequence(d / "c_no_truth.h5", dataclasses.replace(rnd, pose=None, keypoints=None, param_names=None))
    (d / "d_corrupt.h5").write_bytes(b"this is not an HDF5 file")
    return d


@pytest.fixture(scope="module")
def single(data, tmp_path_factory, one_thread):
    out = tmp_path_factory.mktemp("report")
    assert main(["eval", str(data), "--out", str(out)]) == 0
    return out, json.loads((out / "report.json").read_text())


def _strip_timing(sequences):
    return [{k: v for k, v in s.items() if k != "timing"} for s in sequences]


def assert_close_tree(a, b, rel=1e-6, path="report"):
    if isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), path
        for k in a:
            assert_close_tree(a[k], b[k], rel, f"{path}/{k}")
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            assert_close_tree(x, y, rel, f"{path}[{i}]")
    elif isinstance(a, float) and not isinstance(b, bool):
        assert b == pytest.approx(a, rel=rel, abs=1e-12), path
    else:
        assert a == b, path


def test_report_fields_and_accuracy(single, data):
    out, r = single
    assert r["format"] == "torchhand.eval" and r["version"] == 1 and r["processes"] == 1
    assert {"torch", "python", "cores", "commit"} <= r["machine"].keys()
    track = r["settings"]["track"]
    assert track["ecm"]["method"] == "exact" and r["settings"]["init"] == "pose" and track["ecm"]["outliers"]
    names = [s["name"] for s in r["sequences"]]
    assert names == ["000_a_wave", "001_b_random"]
    assert [s["frames"] for s in r["sequences"]] == [6, 5]
    assert r["overall"]["frames"] == 11 and r["overall"]["sequences"] == 2
    for s in r["sequences"] + [r["overall"]]:
        m = s["metrics"]
        assert m["mean_mm"] < 5.0 and m["worst_frame_mm"] < 10.0 and m["auc"] > 0.8 and m["failure_rate"] == 0.0
        assert m["joint_angles"]["mean_deg"] < 5.0 and len(m["joint_angles"]["per_joint_deg"]) == 21
        assert len(m["per_keypoint_mm"]) == 21 and len(m["curve"]["fractions"]) == 51
        t = s["tracking"]  # every fit found the hand: none lost, and the qualities well above the lost level
        assert t["lost_frames"] == 0 and t["lost_share"] == 0.0 and t["mean_quality"] > 0.6
    # overall = frames pooled: the mean is the frame-weighted mean of the sequences' means
    pooled = sum(s["metrics"]["mean_mm"] * s["frames"] for s in r["sequences"]) / 11
    assert r["overall"]["metrics"]["mean_mm"] == pytest.approx(pooled)
    assert r["timing"]["frames_per_second"] > 0 and r["timing"]["per_process"][0]["frames"] == 11
    skipped = {Path(s["path"]).name: s["reason"] for s in r["skipped"]}
    assert set(skipped) == {"c_no_truth.h5", "d_corrupt.h5"}
    assert "FileFormatError" in skipped["d_corrupt.h5"] and "/keypoints" in skipped["c_no_truth.h5"]


def test_csv_and_plots(single):
    out, r = single
    rows = list(csv.DictReader((out / "per_sequence.csv").open()))
    assert [row["name"] for row in rows] == ["000_a_wave", "001_b_random"]
    for row, s in zip(rows, r["sequences"]):
        assert float(row["mean_mm"]) == pytest.approx(s["metrics"]["mean_mm"], rel=1e-5)
        assert int(row["frames"]) == s["frames"]
        assert float(row["lost_share"]) == s["tracking"]["lost_share"] and row["lost_frames"] == "0"
        assert float(row["mean_quality"]) == pytest.approx(s["tracking"]["mean_quality"], rel=1e-5)
    pngs = [r["plots"]["overall_curve"]] + [p for s in r["plots"]["sequences"].values() for p in s.values()]
    assert len(pngs) == 5
    for p in pngs:
        assert (out / p).read_bytes()[:8] == PNG_SIGNATURE
        assert matplotlib.image.imread(out / p).shape[0] > 0
    stray = [p for p in out.rglob("*") if p.name.startswith(".")]
    assert stray == []


def test_results_independent_of_batching(single, data, tmp_path, one_thread):
    out, r = single
    files = [str(data / "b_random.h5"), str(data / "a_wave.h5")]  # another order, one sequence per batch
    rep = evaluate(EvalConfig(inputs=files, out=str(tmp_path), batch_size=1, plots=False))
    by_path = {Path(s["path"]).name: s for s in _strip_timing(rep["sequences"])}
    for s in _strip_timing(r["sequences"]):
        o = dict(by_path[Path(s["path"]).name])
        # the stored float32 results of the float64 tracking: equal, or one unit in the last place apart
        a, b = read_result(out / s["result"]), read_result(tmp_path / o["result"])
        for k in ("pose", "keypoints"):
            torch.testing.assert_close(a[k], b[k], rtol=1.2e-7, atol=1e-7)
        assert torch.equal(a["iterations"], b["iterations"]) and torch.equal(a["converged"], b["converged"])
        for k in ("index", "name", "path", "result"):
            o[k] = s[k]
        # float64 tracking agrees to ~1e-12; the report scores the float32 values the result files hold, whose
        # rounding can differ by one unit in the last place
        assert_close_tree(s, o, rel=1e-6)
    assert rep["plots"] is None and not (tmp_path / "plots").exists()


def test_hull_aware_eval_batches_rigs_of_different_sizes(model32, tmp_path, one_thread, capsys):
    """--hull-aware --low-lag --digit-restarts on two hull sequences of 3 and 4 cameras: one batch (the 3-camera
    rig padded by a repeated camera) gives the results of one sequence per batch; the settings record the flags."""
    d = tmp_path / "hulls"
    d.mkdir()
    fist = motions.fist_closing(model32, frames=3, closing=3)
    for C in (3, 4):
        sim = SimulationConfig(voxels="hull", cameras=C, resolution=64, voxel_size=0.005)
        write_sequence(d / f"fist_{C}.h5", simulate_sequence(model32, fist, sim))
    reports = []
    for batch in ("2", "1"):
        out = tmp_path / f"report_{batch}"
        argv = ["eval", str(d), "--out", str(out), "--hull-aware", "--low-lag", "--digit-restarts", "--batch-size",
                batch, "--no-plots"]  # fmt: skip
        assert main(argv) == 0
        reports.append((out, json.loads((out / "report.json").read_text())))
    (out2, r2), (out1, r1) = reports
    track2 = r2["settings"]["track"]
    assert track2["hull_aware"] is True and track2["digit_restarts"] is True and track2["recover"] is True
    assert track2["ecm"]["stop"] == "step" and track2["ecm"]["max_iters"] == 100  # the low-lag stop
    for a, b in zip(r2["sequences"], r1["sequences"], strict=True):
        ra, rb = read_result(out2 / a["result"]), read_result(out1 / b["result"])
        torch.testing.assert_close(ra["keypoints"], rb["keypoints"], rtol=1.2e-7, atol=1e-7)
    plain = tmp_path / "plain"
    assert main(["eval", str(d), "--out", str(plain), "--no-plots"]) == 0
    r0 = json.loads((plain / "report.json").read_text())
    assert r0["settings"]["track"] == TrackConfig(recover=True).to_dict()
    capsys.readouterr()


def test_carves_sequences_without_points_and_inits_from_keypoints(model32, tmp_path, one_thread):
    poses = motions.wave(model32, 50)[:3]
    seq = simulate_sequence(model32, poses, dataclasses.replace(SIM, voxels="none"))
    assert seq.points is None
    write_sequence(tmp_path / "sil.h5", seq)
    rep = evaluate(
        EvalConfig(inputs=[str(tmp_path / "sil.h5")], out=str(tmp_path / "out"), init="keypoints",
                   voxel_size=0.006, plots=False)
    )  # fmt: skip
    s = rep["sequences"][0]
    assert s["carved"] and s["frames"] == 3 and s["mean_voxels"] > 0
    assert math.isfinite(s["metrics"]["mean_mm"]) and rep["skipped"] == []


def _one_line_error(capsys, argv):
    assert main(argv) == 1
    err = capsys.readouterr().err
    assert err.startswith("torchhand eval: error:") and err.count("\n") == 1 and "Traceback" not in err
    return err


def test_bad_arguments_are_one_line_errors(capsys, tmp_path, data):
    out = tmp_path / "out"
    err = _one_line_error(capsys, ["eval", str(tmp_path / "missing.h5"), "--out", str(out)])
    assert "missing.h5" in err
    empty = tmp_path / "empty"
    empty.mkdir()
    err = _one_line_error(capsys, ["eval", str(empty), "--out", str(out)])
    assert "no *.h5" in err
    err = _one_line_error(capsys, ["eval", str(data / "d_corrupt.h5"), str(data / "c_no_truth.h5"), "--out", str(out)])
    assert "none of the 2" in err
    assert not out.exists()


@pytest.mark.slow
def test_torchrun_two_processes_write_the_same_report(single, data, tmp_path):
    _, r = single
    out = tmp_path / "dist"
    torchrun = Path(sys.executable).parent / "torchrun"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [str(torchrun), "--standalone", "--nproc_per_node=2", "-m", "torchhand", "eval", str(data), "--out", str(out)]
    p = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=180)
    assert p.returncode == 0, p.stderr[-3000:]
    assert p.stdout.count("wrote ") == 1  # rank 0 alone reports
    d = json.loads((out / "report.json").read_text())
    assert d["processes"] == 2 and len(d["timing"]["per_process"]) == 2
    assert sorted(x["frames"] for x in d["timing"]["per_process"]) == [5, 6]  # round-robin: one sequence each
    assert_close_tree(_strip_timing(r["sequences"]), _strip_timing(d["sequences"]))
    assert_close_tree(r["overall"], d["overall"])
    assert d["skipped"] == r["skipped"] and d["settings"] == r["settings"]
    assert (out / "per_sequence.csv").exists() and (out / "plots" / "curve_overall.png").exists()


def test_cli_options_are_recorded(data, tmp_path, one_thread, capsys):
    argv = ["eval", str(data / "b_random.h5"), "--out", str(tmp_path), "--method", "paper", "--init", "keypoints",
            "--no-outliers", "--no-velocity", "--dtype", "float32", "--batch-size", "0", "--no-plots"]  # fmt: skip
    assert main(argv) == 0
    assert capsys.readouterr().out.startswith(f"wrote {tmp_path}/report.json: 1 sequences, 5 frames")
    r = json.loads((tmp_path / "report.json").read_text())
    s, t = r["settings"], r["settings"]["track"]
    assert (t["ecm"]["method"], s["init"], t["ecm"]["outliers"], t["velocity"], s["dtype"]) == (
        "paper",
        "keypoints",
        False,
        False,
        "float32",
    )
    assert r["sequences"][0]["metrics"]["mean_mm"] < 10.0 and r["plots"] is None
    assert sorted(p.name for p in tmp_path.iterdir()) == ["per_sequence.csv", "report.json", "results"]


def comparable(report: dict) -> dict:
    """A report without what differs between runs of the same evaluation: timings, the machine, the file hashes
    (the CSV holds a timing column) and the resume switch."""
    out = {k: v for k, v in report.items() if k not in ("timing", "machine", "files")}
    out["settings"] = {k: v for k, v in report["settings"].items() if k != "resume"}
    out["sequences"] = _strip_timing(report["sequences"])
    return out


@pytest.fixture(scope="module")
def without_voxels(tmp_path_factory, model32):
    d = tmp_path_factory.mktemp("no_voxels")
    poses = motions.random_motion(model32, 5, seed=3)
    write_sequence(d / "a_none.h5", simulate_sequence(model32, poses, dataclasses.replace(SIM, drop=1.0)))
    seq = simulate_sequence(model32, poses, SIM)
    mask = seq.mask.clone()
    mask[1:3] = False  # frames 1 and 2 without voxels
    mask[4, 3:] = False  # frame 4 with three: far fewer than the hand predicts
    write_sequence(d / "b_some.h5", dataclasses.replace(seq, mask=mask))
    return d


def test_item3_eval_reports_a_sequence_without_voxels_as_failed(without_voxels, tmp_path, one_thread, capsys):
    out = tmp_path / "rep"
    assert main(["eval", str(without_voxels), "--out", str(out), "--no-plots"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert "1 failed" in lines[0] and "mean keypoint error" in lines[0]
    assert "7 of 10 frames had no voxels" in lines[1]
    assert any(line.startswith("failed ") and "a_none.h5: no voxels in any of its 5 frames" in line for line in lines)
    r = json.loads((out / "report.json").read_text())
    none, some = r["sequences"]
    assert none["status"] == "failed" and none["metrics"]["mean_mm"] is None and none["metrics"]["auc"] is None
    assert some["status"] == "ok" and some["metrics"]["empty_frames"] == 2 and some["metrics"]["scored_frames"] == 3
    assert r["overall"]["failed"] == ["000_a_none"] and r["overall"]["metrics"]["scored_frames"] == 3
    assert r["overall"]["metrics"]["mean_mm"] == pytest.approx(some["metrics"]["mean_mm"])
    stored = read_result(out / some["result"])
    assert stored["empty"].tolist() == [False, True, True, False, False]
    # only sequences without voxels: the report says so, and the command fails
    assert main(["eval", str(without_voxels / "a_none.h5"), "--out", str(tmp_path / "r2"), "--no-plots"]) == 1
    cap = capsys.readouterr()
    assert "no keypoint error" in cap.out and "5 of 5 frames had no voxels" in cap.out
    assert cap.err == "torchhand eval: error: no sequence had a frame with voxels to score\n"
    assert json.loads((tmp_path / "r2" / "report.json").read_text())["sequences"][0]["status"] == "failed"


def test_item3_track_prints_the_frames_without_voxels(without_voxels, tmp_path, one_thread, capsys):
    assert main(["track", str(without_voxels / "b_some.h5"), "--out", str(tmp_path / "r.h5")]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[1] == "2 of 5 frames had no voxels (left out of the keypoint error)"
    res = read_result(tmp_path / "r.h5")
    true = read_sequence(without_voxels / "b_some.h5").keypoints
    err = (mean_keypoint_error(res["keypoints"], true) * 1e3)[~res["empty"]]
    assert f"mean keypoint error {err.mean():.2f} mm (worst frame {err.max():.2f} mm)" in lines[0]
    assert main(["track", str(without_voxels / "a_none.h5"), "--out", str(tmp_path / "n.h5")]) == 0
    out = capsys.readouterr().out
    assert "no keypoint error: no frame had voxels" in out and "5 of 5 frames had no voxels" in out
    assert read_result(tmp_path / "n.h5")["empty"].all()


def test_item4_sparse_frames_are_counted_in_results_and_report(without_voxels, tmp_path, one_thread, capsys):
    out = tmp_path / "rep"
    assert main(["eval", str(without_voxels / "b_some.h5"), "--out", str(out), "--no-plots"]) == 0
    assert "1 of 5 frames had far fewer voxels than the hand predicts" in capsys.readouterr().out
    r = json.loads((out / "report.json").read_text())
    s = r["sequences"][0]
    assert s["metrics"]["sparse_frames"] == 1 and s["tracking"]["sparse_frames"] == 1
    assert r["overall"]["metrics"]["sparse_frames"] == 1 and r["overall"]["tracking"]["sparse_frames"] == 1
    assert read_result(out / s["result"])["sparse"].tolist() == [False, False, False, False, True]
    assert next(csv.DictReader((out / "per_sequence.csv").open()))["sparse_frames"] == "1"


def test_item7_results_are_stored_per_sequence_and_resume_skips_them(single, data, tmp_path, one_thread):
    ref_out, ref = single
    for s in ref["sequences"]:  # written as each batch finished, with the settings and the input's identity
        stored = read_result(ref_out / s["result"])
        a = stored["attrs"]
        assert a["input_sha256"] == input_identity(s["path"])["sha256"] and a["source"] == s["path"]
        assert json.loads(a["settings"]) == result_settings(EvalConfig(inputs=[str(data)]))
        assert torch.equal(stored["keypoints"], stored["keypoints"].float()) and stored["pose"].shape[0] == s["frames"]
    out = tmp_path / "rep"
    shutil.copytree(ref_out / "results", out / "results")
    cfg = EvalConfig(inputs=[str(data)], out=str(out), resume=True)
    rep = evaluate(cfg)
    assert rep["timing"]["resumed_sequences"] == 2 and rep["timing"]["per_process"][0]["frames"] == 0
    assert all(s["timing"]["resumed"] for s in rep["sequences"])
    assert comparable(rep) == comparable(ref)  # exactly: the report scores what the result files hold
    # other settings: tracked again
    rep = evaluate(dataclasses.replace(cfg, track=cfg.track.with_flags(method="paper"), plots=False))
    assert rep["timing"]["resumed_sequences"] == 0
    rep = evaluate(dataclasses.replace(cfg, plots=False))  # the paper results are stored now: exact ones again
    assert rep["timing"]["resumed_sequences"] == 0
    # a touched input keeps its result; a changed one is tracked again
    os.utime(data / "a_wave.h5")
    changed = tmp_path / "in"
    shutil.copytree(data, changed)
    with h5py.File(changed / "b_random.h5", "a") as f:
        f.attrs["note"] = "edited"
    shutil.copytree(out / "results", tmp_path / "rep2" / "results")
    rep = evaluate(dataclasses.replace(cfg, inputs=[str(changed)], out=str(tmp_path / "rep2"), plots=False))
    assert [s["timing"]["resumed"] for s in rep["sequences"]] == [True, False]


def test_item7_resume_after_a_crash_mid_evaluation_reproduces_the_report(single, data, tmp_path, one_thread,
                                                                         monkeypatch):  # fmt: skip
    _, ref = single
    out = tmp_path / "rep"
    calls = []
    real = evaluate_module._track_batch

    def crash_on_second_batch(*args, **kwargs):
        if calls:
            raise RuntimeError("killed")
        calls.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(evaluate_module, "_track_batch", crash_on_second_batch)
    with pytest.raises(RuntimeError, match="killed"):
        evaluate(EvalConfig(inputs=[str(data)], out=str(out), batch_size=1))
    assert (
        sorted(p.name for p in (out / "results").iterdir()) == ["000_a_wave.h5"] and not (out / "report.json").exists()
    )
    monkeypatch.setattr(evaluate_module, "_track_batch", real)
    rep = evaluate(EvalConfig(inputs=[str(data)], out=str(out), batch_size=1, resume=True))
    assert [s["timing"]["resumed"] for s in rep["sequences"]] == [True, False]
    got = comparable(rep)
    assert got["settings"].pop("batch_size") == 1  # the reference tracked both in one batch
    want = comparable(ref)
    want["settings"].pop("batch_size")
    assert_close_tree(want, got, rel=1e-6)
    assert json.loads((out / "report.json").read_text()) == rep
