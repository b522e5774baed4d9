"""Tests of torchhand.eval.report: records to the report dict and its CSV, with made-up estimates."""

import csv
import hashlib
import json

import pytest
import torch

from torchhand.eval import report
from torchhand.eval.evaluation import EvalConfig
from torchhand.eval.metrics import summarize
from torchhand.eval.report import (
    CSV_COLUMNS,
    SequenceRecord,
    SkippedFile,
    build_report,
    sequence_name,
    tracking_stats,
    write_csv,
    write_report,
)


def record(index: int, T: int, offset: float, with_pose: bool = True) -> SequenceRecord:
    g = torch.Generator().manual_seed(index)
    true_kp = torch.randn(T, 21, 3, generator=g, dtype=torch.float64) * 0.05
    true_pose = torch.randn(T, 27, generator=g, dtype=torch.float64) * 0.1
    return SequenceRecord(
        index=index, path=f"/data/seq {index}.h5", carved=False, mean_voxels=100.0 + index,
        true_keypoints=true_kp, true_pose=true_pose if with_pose else None,
        pose=(true_pose + offset).float(), keypoints=(true_kp + offset).float(),
        iterations=torch.full((T,), 5), converged=torch.ones(T, dtype=torch.bool),
        empty=torch.zeros(T, dtype=torch.bool),
        batch=0, batch_seconds=2.0, batch_frames=10,
    )  # fmt: skip


def test_names_and_tracking_stats():
    assert sequence_name(7, "/x/my seq (1).h5") == "007_my_seq_1_"
    assert sequence_name(12, "/x/a.b.h5") == "012_a.b"
    stats = tracking_stats(torch.tensor([2, 4]), torch.tensor([True, False]), torch.tensor([False, True]))
    assert stats == {"mean_iterations": 3.0, "converged_fraction": 0.5, "empty_frames": 1, "sparse_frames": 0,
                     "lost_frames": 0, "lost_share": None, "mean_quality": None}  # fmt: skip


def test_report_has_each_sequences_lost_share_and_mean_quality(tmp_path):
    records = [record(0, 4, 0.001), record(1, 5, 0.002), record(2, 3, 0.001)]
    # sequence 0: one of its 3 fitted frames lost (frame 3 has no voxels: not counted, whatever its flags)
    records[0].empty = torch.tensor([False, False, False, True])
    records[0].quality = torch.tensor([0.8, 0.1, 0.9, 0.0])
    records[0].lost = torch.tensor([False, True, False, False])
    # sequence 1: none lost, one frame sparse; sequence 2: quality not recorded (a result file without it)
    records[1].sparse = torch.tensor([False, False, True, False, False])
    records[1].quality = torch.tensor([0.7, 0.7, 0.0, 0.7, 0.7])
    records[1].lost = torch.zeros(5, dtype=torch.bool)
    records[2].quality, records[2].lost = torch.full((3,), -1.0), torch.zeros(3, dtype=torch.bool)
    rep = build_report(EvalConfig(inputs=["x"], out=str(tmp_path)), records, [], 1, {}, {})
    t = [s["tracking"] for s in rep["sequences"]]
    assert (t[0]["lost_frames"], t[0]["lost_share"]) == (1, pytest.approx(1 / 3))
    assert t[0]["mean_quality"] == pytest.approx(0.6)
    assert (t[1]["lost_frames"], t[1]["lost_share"], t[1]["mean_quality"]) == (0, 0.0, pytest.approx(0.7))
    assert (t[2]["lost_frames"], t[2]["lost_share"], t[2]["mean_quality"]) == (0, None, None)
    o = rep["overall"]["tracking"]
    assert (o["lost_frames"], o["lost_share"]) == (1, pytest.approx(1 / 7))
    assert o["mean_quality"] == pytest.approx((1.8 + 2.8) / 7)
    write_report(tmp_path, rep, records, plots=False)
    saved = json.loads((tmp_path / "report.json").read_text())
    assert saved["sequences"][0]["tracking"]["lost_share"] == pytest.approx(1 / 3)
    rows = list(csv.DictReader((tmp_path / "per_sequence.csv").open()))
    assert [r["lost_frames"] for r in rows] == ["1", "0", "0"]
    assert float(rows[0]["lost_share"]) == pytest.approx(1 / 3) and rows[2]["lost_share"] == ""
    assert float(rows[1]["mean_quality"]) == pytest.approx(0.7) and rows[2]["mean_quality"] == ""
    # records without quality at all (an older caller): nothing judged
    plain = build_report(EvalConfig(inputs=["x"], out=str(tmp_path)), [record(0, 4, 0.001)], [], 1, {}, {})
    assert plain["overall"]["tracking"]["lost_share"] is None


def test_report_pools_frames_and_lists_skipped_files(tmp_path):
    records = [record(0, 4, 0.001), record(2, 6, 0.002)]
    skipped = [SkippedFile(1, "/data/bad.h5", "FileFormatError: bad")]
    config = EvalConfig(inputs=["/data"], out=str(tmp_path))
    rep = build_report(config, records, skipped, 1, {"track_seconds": 2.0}, {"cores": 2})
    assert list(rep) == ["format", "version", "machine", "processes", "settings", "timing", "overall", "sequences",
                         "skipped"]  # fmt: skip
    assert rep["skipped"] == [{"index": 1, "path": "/data/bad.h5", "reason": "FileFormatError: bad"}]
    assert [s["name"] for s in rep["sequences"]] == ["000_seq_0", "002_seq_2"]
    kp = torch.cat([r.keypoints.double() for r in records])
    true = torch.cat([r.true_keypoints for r in records])
    pose = torch.cat([r.pose.double() for r in records])
    true_pose = torch.cat([r.true_pose for r in records])
    assert rep["overall"]["metrics"] == summarize(kp, true, pose, true_pose)
    assert rep["overall"]["frames"] == 10 and rep["sequences"][1]["timing"]["batch_frames_per_second"] == 5.0
    assert rep["settings"]["inputs"] == ["/data"] and "out" not in rep["settings"]
    write_csv(tmp_path / "s.csv", rep["sequences"])
    rows = list(csv.DictReader((tmp_path / "s.csv").open()))
    assert list(rows[0]) == CSV_COLUMNS and [r["name"] for r in rows] == ["000_seq_0", "002_seq_2"]
    assert float(rows[1]["mean_mm"]) == pytest.approx(rep["sequences"][1]["metrics"]["mean_mm"], rel=1e-5)


def test_joint_angles_over_the_sequences_that_have_a_pose(tmp_path):
    records = [record(0, 4, 0.001), record(1, 3, 0.002, with_pose=False)]
    rep = build_report(EvalConfig(inputs=["x"], out=str(tmp_path)), records, [], 1, {}, {})
    assert rep["sequences"][1]["metrics"]["joint_angles"] is None
    ja = rep["overall"]["metrics"]["joint_angles"]
    assert (
        ja
        == summarize(records[0].keypoints, records[0].true_keypoints, records[0].pose, records[0].true_pose)[
            "joint_angles"
        ]
    )


def test_item3_a_sequence_without_voxels_is_reported_failed(tmp_path):
    records = [record(0, 4, 0.001), record(1, 3, 0.002)]
    records[1].empty = torch.ones(3, dtype=torch.bool)  # no voxels in any frame: its pose is the start's
    records[1].keypoints = records[1].true_keypoints.float()  # "perfect", were it scored
    records[0].empty = torch.tensor([False, True, False, False])
    records[0].sparse = torch.tensor([True, False, False, False])
    rep = build_report(EvalConfig(inputs=["x"], out=str(tmp_path)), records, [], 1, {}, {})
    ok, bad = rep["sequences"]
    assert (ok["status"], ok["reason"]) == ("ok", None)
    assert bad["status"] == "failed" and bad["reason"] == "no voxels in any of its 3 frames"
    assert bad["metrics"]["mean_mm"] is None and bad["metrics"]["auc"] is None and bad["metrics"]["empty_frames"] == 3
    assert rep["overall"]["failed"] == ["001_seq_1"]
    o = rep["overall"]["metrics"]
    assert (o["frames"], o["scored_frames"], o["empty_frames"], o["sparse_frames"]) == (7, 3, 4, 1)
    assert o["mean_mm"] == pytest.approx(ok["metrics"]["mean_mm"])  # the failed sequence adds nothing
    assert ok["tracking"]["sparse_frames"] == 1 and rep["overall"]["tracking"]["empty_frames"] == 4
    write_csv(tmp_path / "s.csv", rep["sequences"])
    rows = list(csv.DictReader((tmp_path / "s.csv").open()))
    assert rows[1]["status"] == "failed" and rows[1]["mean_mm"] == "" and rows[1]["auc"] == ""
    assert rows[0]["sparse_frames"] == "1" and rows[0]["empty_frames"] == "1"


def test_item7_write_report_lists_its_files_and_removes_what_it_no_longer_lists(tmp_path):
    records = [record(0, 4, 0.001), record(2, 3, 0.002)]
    for r in records:
        r.result = f"results/{sequence_name(r.index, r.path)}.h5"
        (tmp_path / r.result).parent.mkdir(exist_ok=True)
        (tmp_path / r.result).write_bytes(b"result " + r.result.encode())
    stale = [tmp_path / "plots" / "curve_005_gone.png", tmp_path / "plots" / "error_005_gone.png",
             tmp_path / "results" / "005_gone.h5"]  # fmt: skip
    for p in stale:
        p.parent.mkdir(exist_ok=True)
        p.write_bytes(b"from an earlier report")
    (tmp_path / "plots" / "notes.txt").write_text("not the report's")
    rep = build_report(EvalConfig(inputs=["x"], out=str(tmp_path)), records, [], 1, {}, {})
    write_report(tmp_path, rep, records, plots=True)
    assert not any(p.exists() for p in stale) and (tmp_path / "plots" / "notes.txt").exists()
    saved = json.loads((tmp_path / "report.json").read_text())
    assert saved == rep and set(saved["files"]) == {
        "per_sequence.csv", "plots/curve_overall.png", "plots/curve_000_seq_0.png", "plots/error_000_seq_0.png",
        "plots/curve_002_seq_2.png", "plots/error_002_seq_2.png", "results/000_seq_0.h5", "results/002_seq_2.h5",
    }  # fmt: skip
    for p, entry in saved["files"].items():
        data = (tmp_path / p).read_bytes()
        assert entry == {"bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}, p
    write_report(tmp_path, build_report(EvalConfig(inputs=["x"], out=str(tmp_path)), records, [], 1, {}, {}),
                 records, plots=False)  # fmt: skip
    assert sorted(p.name for p in (tmp_path / "plots").iterdir()) == ["notes.txt"]


def test_item7_an_interrupted_report_write_leaves_no_report_json(tmp_path, monkeypatch):
    records = [record(0, 4, 0.001)]
    config = EvalConfig(inputs=["x"], out=str(tmp_path))
    write_report(tmp_path, build_report(config, records, [], 1, {}, {}), records, plots=False)
    assert (tmp_path / "report.json").exists()

    def killed(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(report, "write_csv", killed)
    with pytest.raises(KeyboardInterrupt):
        write_report(tmp_path, build_report(config, records, [], 1, {}, {}), records, plots=False)
    # the old report.json is gone before anything of the new report is written: never an old report beside new files
    assert not (tmp_path / "report.json").exists()
