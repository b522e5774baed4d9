import json
import subprocess
import sys

from torchhand.cli import main


def test_help_and_version(capsys):
    r = subprocess.run([sys.executable, "-m", "torchhand", "--help"], capture_output=True, text=True)
    assert r.returncode == 0 and "model" in r.stdout
    r = subprocess.run([sys.executable, "-m", "torchhand", "--version"], capture_output=True, text=True)
    assert r.returncode == 0 and "torchhand" in r.stdout


def test_model_table_and_json(capsys, tmp_path):
    assert main(["model"]) == 0
    out = capsys.readouterr().out
    assert "thumb_cmc_abd" in out and "little_tip" in out
    assert main(["model", "--json", "--urdf-out", str(tmp_path / "h.urdf")]) == 0
    info = json.loads(capsys.readouterr().out)
    assert len(info["parameters"]) == 27 and len(info["segments"]) == 16 and len(info["keypoints"]) == 21
    assert (tmp_path / "h.urdf").read_text().startswith("<?xml")


def test_model_bad_hand_file_is_one_line(capsys, tmp_path):
    bad = tmp_path / "bad.urdf"
    bad.write_text("<robot>")
    assert main(["model", "--hand", str(bad)]) == 1
    err = capsys.readouterr().err
    assert err.startswith("torchhand model: error:") and err.count("\n") == 1
