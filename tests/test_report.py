"""Tests of torchhand.eval.report: records to the report dict and its CSV, with made-up estimates."""

import csv

import pytest
import torch

from torchhand.eval.evaluate import EvalConfig
from torchhand.eval.metrics import summarize
from torchhand.eval.report import (
    CSV_COLUMNS,
    SequenceRecord,
    SkippedFile,
    build_report,
    sequence_name,
    tracking_stats,
    write_csv,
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
    assert stats == {"mean_iterations": 3.0, "converged_fraction": 0.5, "empty_frames": 1}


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
