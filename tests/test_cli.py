import json
import subprocess
import sys

import pytest

from torchhand.cli import main


def test_entry_point_help_imports_no_heavy_dependency():
    """The one subprocess test: the module entry point runs, and ``--help`` stays light."""
    r = subprocess.run(
        [sys.executable, "-X", "importtime", "-m", "torchhand", "--help"], capture_output=True, text=True
    )
    assert r.returncode == 0 and all(c in r.stdout for c in ("model", "simulate", "carve", "track", "eval", "demo"))
    imported = {line.rsplit("|", 1)[-1].strip().split(".")[0] for line in r.stderr.splitlines() if "|" in line}
    assert not imported & {"h5py", "kornia", "matplotlib", "pytorch_kinematics"}


def test_version_and_no_command(capsys):
    with pytest.raises(SystemExit) as info:
        main(["--version"])
    assert info.value.code == 0 and capsys.readouterr().out.startswith("torchhand ")
    assert main([]) == 2 and "COMMAND" in capsys.readouterr().out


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


def test_simulate_carve_track_round_trip(tmp_path, capsys):
    import torch

    from torchhand.data import read_result, read_sequence
    from torchhand.eval.metrics import mean_keypoint_error

    torch.set_num_threads(1)
    seq = tmp_path / "wave.h5"
    args = ["simulate", "--motion", "random", "--frames", "5", "--voxel-size", "0.005", "--cameras", "3"]
    assert main([*args, "--resolution", "64", "--out", str(seq)]) == 0
    s = read_sequence(seq)
    assert s.num_frames == 5 and s.points is not None and s.silhouettes.shape[1] == 3
    carved = tmp_path / "carved.h5"
    assert main(["carve", str(seq), "--out", str(carved), "--voxel-size", "0.005"]) == 0
    assert read_sequence(carved).labels is None
    res = tmp_path / "res.h5"
    assert main(["track", str(seq), "--out", str(res), "--init", "keypoints"]) == 0
    out = capsys.readouterr().out
    r = read_result(res)
    assert r["pose"].shape == (5, 27) and r["attrs"]["method"] == "exact"
    err = mean_keypoint_error(r["keypoints"], s.keypoints) * 1e3  # (T,) mm
    assert err.mean() < 3.0
    assert f"mean keypoint error {err.mean():.2f} mm (worst frame {err.max():.2f} mm)" in out


def test_simulate_and_track_errors(tmp_path, capsys):
    assert main(["simulate", "--poses", str(tmp_path / "missing.npy"), "--out", str(tmp_path / "x.h5")]) == 1
    assert capsys.readouterr().err.count("\n") == 1
    bad = tmp_path / "bad.h5"
    bad.write_bytes(b"not hdf5")
    assert main(["track", str(bad), "--out", str(tmp_path / "r.h5")]) == 1
    err = capsys.readouterr().err
    assert err.startswith("torchhand track: error:") and err.count("\n") == 1
    assert not (tmp_path / "r.h5").exists()


def test_track_without_the_start_it_needs(tmp_path, capsys):
    import dataclasses

    from tests.sequence_helpers import make_sequence
    from torchhand.data import write_sequence

    write_sequence(tmp_path / "s.h5", dataclasses.replace(make_sequence(), pose=None, param_names=None))
    assert main(["track", str(tmp_path / "s.h5"), "--out", str(tmp_path / "r.h5")]) == 1
    err = capsys.readouterr().err
    why = "no /pose ground truth for init 'pose' (try init 'keypoints')"
    assert err == f"torchhand track: error: {tmp_path / 's.h5'}: {why}\n"
    assert not (tmp_path / "r.h5").exists()


def test_simulate_with_rig_file(tmp_path, capsys):
    from torchhand.data import read_sequence
    from torchhand.observe.cameras import default_rig

    rig = default_rig(3, resolution=48)
    rig.save(tmp_path / "rig.json")
    out = tmp_path / "s.h5"
    assert (
        main(["simulate", "--motion", "open", "--frames", "2", "--rig", str(tmp_path / "rig.json"), "--out", str(out)])
        == 0
    )
    s = read_sequence(out)
    assert s.silhouettes.shape[1:] == (3, 48, 48)
    assert (tmp_path / "bad.json").write_text("{") and main(
        ["simulate", "--rig", str(tmp_path / "bad.json"), "--out", str(tmp_path / "t.h5")]
    ) == 1
