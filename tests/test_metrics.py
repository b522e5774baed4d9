import json
import math

import pytest
import torch

from torchhand.errors import ShapeError, TorchhandError
from torchhand.eval.metrics import (
    DEFAULT_THRESHOLDS,
    failure_rate,
    joint_angle_errors,
    joint_angle_summary,
    keypoint_errors,
    mean_keypoint_error,
    summarize,
    worst_keypoint_curve,
)
from torchhand.layout import JOINT_NAMES, KEYPOINT_NAMES


def _keypoints(*shape, seed=0, scale=0.01):
    g = torch.Generator().manual_seed(seed)
    true = torch.randn(*shape, 21, 3, generator=g, dtype=torch.float64) * 0.05
    pred = true + torch.randn(*shape, 21, 3, generator=g, dtype=torch.float64) * scale
    return pred, true


def _naive_errors(pred, true):
    """Per keypoint, by Python loops: (F, 21)."""
    P, Q = pred.reshape(-1, 21, 3).tolist(), true.reshape(-1, 21, 3).tolist()
    return [[math.sqrt(sum((a - b) ** 2 for a, b in zip(p, q))) for p, q in zip(fp, fq)] for fp, fq in zip(P, Q)]


def test_keypoint_errors_match_naive_with_leading_dims():
    pred, true = _keypoints(2, 3)
    e = keypoint_errors(pred, true)
    assert e.shape == (2, 3, 21)
    naive = torch.tensor(_naive_errors(pred, true), dtype=torch.float64).reshape(2, 3, 21)
    torch.testing.assert_close(e, naive)
    torch.testing.assert_close(mean_keypoint_error(pred, true), naive.mean(-1))


def test_keypoint_errors_mixed_dtypes_and_bad_shapes():
    pred, true = _keypoints(4)
    e = keypoint_errors(pred.float(), true)
    assert e.dtype == torch.float64
    with pytest.raises(ShapeError):
        keypoint_errors(pred[:, :20], true[:, :20])
    with pytest.raises(ShapeError):
        keypoint_errors(pred, true[:3])


def test_joint_angle_errors_match_naive():
    g = torch.Generator().manual_seed(1)
    a, b = torch.randn(5, 27, generator=g), torch.randn(5, 27, generator=g)
    e = joint_angle_errors(a, b)
    assert e.shape == (5, 21)
    naive = torch.tensor([[abs(a[f, 6 + j].item() - b[f, 6 + j].item()) for j in range(21)] for f in range(5)])
    torch.testing.assert_close(e, naive)
    # the palm does not count
    c = b.clone()
    c[:, :6] += 1.0
    assert joint_angle_errors(c, b).abs().max() == 0
    with pytest.raises(ShapeError):
        joint_angle_errors(a[:, :26], b[:, :26])


def test_worst_keypoint_curve_matches_naive():
    pred, true = _keypoints(40, scale=0.015)
    e = keypoint_errors(pred, true)
    curve = worst_keypoint_curve(e)
    assert curve.thresholds.shape == (51,) and curve.fractions.shape == (51,)
    worst = [max(row) for row in _naive_errors(pred, true)]
    naive = [sum(w <= t for w in worst) / len(worst) for t in DEFAULT_THRESHOLDS]
    torch.testing.assert_close(curve.fractions, torch.tensor(naive, dtype=torch.float64))
    ts = DEFAULT_THRESHOLDS
    area = sum((ts[i + 1] - ts[i]) * (naive[i] + naive[i + 1]) / 2 for i in range(len(ts) - 1))
    assert curve.auc == pytest.approx(area / (ts[-1] - ts[0]), rel=1e-12)
    assert 0.0 <= curve.auc <= 1.0
    assert bool((curve.fractions[1:] >= curve.fractions[:-1]).all())  # a cumulative distribution


def test_worst_keypoint_curve_known_answers():
    zero = torch.zeros(7, 21)
    c = worst_keypoint_curve(zero)
    assert c.auc == pytest.approx(1.0) and bool((c.fractions == 1).all())
    far = torch.full((7, 21), 1.0)
    assert worst_keypoint_curve(far).auc == 0.0
    # one frame at exactly 10 mm worst error, thresholds 0, 10, 20 mm: fractions 0, 1, 1; area (0.5 + 1) / 2
    e = torch.zeros(1, 21, dtype=torch.float64)
    e[0, 3] = 0.010
    c = worst_keypoint_curve(e, [0.0, 0.010, 0.020])
    assert c.fractions.tolist() == [0.0, 1.0, 1.0]
    assert c.auc == pytest.approx(0.75)
    empty = worst_keypoint_curve(torch.zeros(0, 21))
    assert empty.auc == 0.0
    with pytest.raises(TorchhandError):
        worst_keypoint_curve(e, [0.0, 0.02, 0.01])
    with pytest.raises(ShapeError):
        worst_keypoint_curve(e, [0.01])


def test_failure_rate_matches_naive():
    pred, true = _keypoints(50, scale=0.015)
    e = keypoint_errors(pred, true)
    naive = sum(sum(row) / 21 > 0.020 for row in _naive_errors(pred, true)) / 50
    assert failure_rate(e) == pytest.approx(naive)
    assert failure_rate(e, threshold=0.0) == 1.0
    assert failure_rate(e, threshold=10.0) == 0.0
    assert failure_rate(torch.zeros(0, 21)) == 0.0


def test_summarize_matches_naive_and_is_json():
    pred, true = _keypoints(30, scale=0.004)
    g = torch.Generator().manual_seed(3)
    tp = torch.randn(30, 27, generator=g, dtype=torch.float64)
    pp = tp + 0.01 * torch.randn(30, 27, generator=g, dtype=torch.float64)
    s = summarize(pred, true, pp, tp)
    json.dumps(s)  # plain Python numbers only
    naive = _naive_errors(pred, true)
    frames = [sum(r) / 21 for r in naive]
    assert s["frames"] == 30
    assert s["mean_mm"] == pytest.approx(1e3 * sum(frames) / 30)
    assert s["median_mm"] == pytest.approx(1e3 * sorted(frames)[14])  # torch.median: the lower middle value
    assert s["worst_frame_mm"] == pytest.approx(1e3 * max(frames))
    assert s["max_mm"] == pytest.approx(1e3 * max(max(r) for r in naive))
    assert list(s["per_keypoint_mm"]) == list(KEYPOINT_NAMES)
    for j, name in enumerate(KEYPOINT_NAMES):
        assert s["per_keypoint_mm"][name] == pytest.approx(1e3 * sum(r[j] for r in naive) / 30)
    assert len(s["curve"]["thresholds_mm"]) == 51 and s["curve"]["thresholds_mm"][-1] == pytest.approx(50.0)
    assert s["auc"] == pytest.approx(worst_keypoint_curve(keypoint_errors(pred, true)).auc)
    assert s["failure_rate"] == 0.0 and s["failure_threshold_mm"] == pytest.approx(20.0)
    ja = s["joint_angles"]
    assert list(ja["per_joint_deg"]) == list(JOINT_NAMES)
    d = (pp[:, 6:] - tp[:, 6:]).abs()
    assert ja["mean_deg"] == pytest.approx(math.degrees(d.mean().item()))
    assert ja["per_joint_deg"]["middle_pip"] == pytest.approx(
        math.degrees(d[:, JOINT_NAMES.index("middle_pip")].mean())
    )
    assert joint_angle_summary(pp, tp) == ja


def test_summarize_without_poses_and_errors():
    pred, true = _keypoints(2, 4)  # leading dims are frames
    s = summarize(pred, true)
    assert s["frames"] == 8 and s["joint_angles"] is None
    with pytest.raises(TorchhandError):
        summarize(pred, true, pred_pose=torch.zeros(8, 27))
    with pytest.raises(ShapeError):
        summarize(pred, true, torch.zeros(7, 27), torch.zeros(7, 27))


def test_item3_summarize_leaves_empty_frames_out_and_counts_them():
    pred, true = _keypoints(10, scale=0.004)
    pred[[2, 7]] += 0.5  # frames without voxels: whatever pose they kept is not an estimate
    g = torch.Generator().manual_seed(4)
    tp = torch.randn(10, 27, generator=g, dtype=torch.float64)
    pp = tp + 0.01 * torch.randn(10, 27, generator=g, dtype=torch.float64)
    empty = torch.zeros(10, dtype=torch.bool)
    empty[[2, 7]] = True
    s = summarize(pred, true, pp, tp, empty=empty)
    keep = ~empty
    ref = summarize(pred[keep], true[keep], pp[keep], tp[keep])
    assert (s["frames"], s["scored_frames"], s["empty_frames"], s["sparse_frames"]) == (10, 8, 2, 0)
    assert ref["frames"] == ref["scored_frames"] == 8 and ref["empty_frames"] == 0
    for k in ref:
        if k not in ("frames", "scored_frames", "empty_frames"):
            assert s[k] == ref[k], k
    assert s["mean_mm"] < 10.0 and s["failure_rate"] == 0.0  # the 500 mm frames do not count


def test_item3_summarize_of_only_empty_frames_measures_nothing():
    pred, true = _keypoints(4)
    s = summarize(pred, pred.clone(), torch.zeros(4, 27), torch.zeros(4, 27), empty=torch.ones(4, dtype=torch.bool))
    json.dumps(s)
    assert (s["frames"], s["scored_frames"], s["empty_frames"]) == (4, 0, 4)
    for k in ("mean_mm", "median_mm", "worst_frame_mm", "max_mm", "auc", "failure_rate"):
        assert s[k] is None, k  # not 0 mm and AUC 0.99: nothing was measured
    assert set(s["per_keypoint_mm"].values()) == {None} and set(s["curve"]["fractions"]) == {None}
    assert s["joint_angles"]["mean_deg"] is None
    with pytest.raises(ShapeError, match="empty"):
        summarize(pred, true, empty=torch.ones(3, dtype=torch.bool))
    with pytest.raises(ShapeError, match="sparse"):
        summarize(pred, true, sparse=torch.ones(4))


def test_item4_summarize_counts_sparse_frames():
    pred, true = _keypoints(6)
    sparse = torch.tensor([True, False, True, False, False, False])
    s = summarize(pred, true, sparse=sparse)
    assert s["sparse_frames"] == 2 and s["scored_frames"] == 6  # counted, and scored like the others
    assert s["mean_mm"] == summarize(pred, true)["mean_mm"]
