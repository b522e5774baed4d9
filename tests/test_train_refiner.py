"""The worked example (scripts/train_refiner.py): its network, its settings, and its --quick run end to end.

The library pieces it uses (torchhand.nn rotations, frames, heads, hypotheses) have their own tests."""

from __future__ import annotations

import json
import math
import runpy
import sys
from pathlib import Path

import pytest
import torch
import train_refiner as T

from torchhand import HandModel
from torchhand.errors import TorchhandError

SCRIPT = Path(__file__).resolve().parent.parent / "scripts" / "train_refiner.py"


def test_the_start_of_the_network_is_the_prior_mean_with_the_fingers_along_the_longest_axis():
    model = HandModel()
    start = (model.lower[6:] + model.upper[6:]) / 2
    net = T.PosePointNet(model, width=32, hypotheses=4, start_joints=start)
    with torch.no_grad():
        net.pose_head.linear.weight.zero_()
        head = net(torch.randn(2, 16, 3))
    assert torch.allclose(head.joints, start.expand(2, 4, -1), atol=1e-5)
    fingers = head.R[..., :, 1]  # the hand's y axis in the canonical frame
    assert torch.allclose(fingers[..., 0].abs(), torch.ones(2, 4), atol=1e-6)  # along the first principal axis
    assert len({tuple(r.round().flatten().tolist()) for r in head.R[0]}) == 4  # four distinct hypotheses


def test_bad_settings_are_typed_errors():
    with pytest.raises(TorchhandError, match="test_seed"):
        T.TrainConfig(train_seed=3, test_seed=3)
    with pytest.raises(TorchhandError, match="num_points"):
        T.TrainConfig(num_points=64, cache_points=32)
    with pytest.raises(TorchhandError, match="hypotheses"):
        T.PosePointNet(HandModel(), hypotheses=5)


@pytest.mark.slow
def test_quick_run_end_to_end(tmp_path, monkeypatch, capsys):
    out = tmp_path / "run"
    monkeypatch.setattr(sys, "argv", [str(SCRIPT), "--quick", "--out", str(out)])
    with pytest.raises(SystemExit) as exit_info:
        runpy.run_path(str(SCRIPT), run_name="__main__")
    assert exit_info.value.code == 0
    printed = capsys.readouterr().out
    assert "| supervised network + HandRefiner |" in printed
    payload = json.loads((out / "results.json").read_text())
    png = (out / "train_refiner.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    assert not list(out.glob(".*tmp-*"))  # atomic writes leave no temporary file
    saved = torch.load(out / "networks.pt", weights_only=True)
    net = T.PosePointNet(HandModel(), width=saved["config"]["width"], hypotheses=saved["config"]["hypotheses"])
    net.load_state_dict(saved["self_supervised"]["network"])
    res, hist = payload["results"], payload["history"]
    n = payload["config"]["test_samples"]
    for key, _ in T.VARIANTS:
        assert len(res[key]["per_frame_mm"]) == n
        assert all(math.isfinite(x) for x in res[key]["per_frame_mm"])
    # both networks learnt something within a few epochs, from labels and from the voxels alone
    for key in ("supervised", "self_supervised"):
        err = hist[key]["test_error_mm"]
        assert len(err) == payload["config"]["epochs" if key == "supervised" else "self_epochs"] + 1
        assert err[-1] < 0.8 * err[0], (key, err)
    # the refiner brings both networks' poses closer to the truth
    assert res["supervised_refined"]["mean_mm"] < 0.5 * res["supervised"]["mean_mm"]
    assert res["self_supervised_refined"]["median_mm"] < 0.5 * res["self_supervised"]["median_mm"]
    assert 0 < res["supervised_refined"]["converged"] <= 1
    assert set(payload["targets"]) >= {"refined_error_at_most_a_third", "self_supervised_refined_within_1.5x",
                                       "self_supervised_kept_within_1.5x"}  # fmt: skip
    # the refiner's verdict: the frames it keeps (not lost) are the closer ones
    for key in ("supervised_refined", "self_supervised_refined"):
        r = res[key]
        assert 0 < r["kept"] <= 1 and r["kept_mean_mm"] <= r["mean_mm"] + 1e-9
    # the label sets were generated with distinct seeds and are reused by a rerun
    manifests = [json.loads((out / f"labels_{s}" / "manifest.json").read_text()) for s in ("train", "test")]
    assert manifests[0]["config"]["seed"] != manifests[1]["config"]["seed"]
    assert manifests[0]["samples"] == payload["config"]["train_samples"]
