import json

import pytest
import torch

from tests.test_plots import assert_line_across, assert_png
from torchhand.cli import main


@pytest.mark.slow
def test_demo_reduced(tmp_path, capsys):
    torch.set_num_threads(1)
    assert main(["demo", "--out", str(tmp_path), "--frames", "10", "--voxel-size", "0.005", "--cameras", "4"]) == 0
    out = capsys.readouterr().out
    assert "variant" in out and "exact" in out and "paper" in out
    res = json.loads((tmp_path / "results.json").read_text())
    rows = {(r["variant"].split()[0], r["method"]): r for r in res["rows"]}
    assert set(rows) == {("cylinders", "exact"), ("cylinders", "paper"), ("hull", "exact"), ("hull", "paper")}
    assert rows[("cylinders", "exact")]["mean_mm"] < 2.0
    assert rows[("cylinders", "paper")]["mean_mm"] < 5.0
    assert rows[("hull", "exact")]["mean_mm"] < 8.0
    for r in res["rows"]:
        assert r["frames_per_s"] > 0 and r["em_iters"] >= 1
    for name in ("ellipsoids", "joint_angles", "keypoint_error"):
        img = assert_png(tmp_path / f"{name}.png", tmp_path)
    for colour in ("C0", "C1", "C2", "C3"):  # the four variant/method lines of the error over time
        assert_line_across(img, colour)


def test_demo_bad_arguments(capsys):
    assert main(["demo", "--frames", "2"]) == 1
    assert capsys.readouterr().err.startswith("torchhand demo: error:")
