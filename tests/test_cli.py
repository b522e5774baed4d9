import json
import os
import subprocess
import sys

import pytest
import torch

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


def test_track_hull_aware_and_low_lag(tmp_path, capsys):
    """track --hull-aware (the file's cameras) --low-lag --digit-restarts on a carved hull: recorded in the result's
    attributes."""
    import torch

    from torchhand.data import read_result, read_sequence
    from torchhand.eval.metrics import mean_keypoint_error

    torch.set_num_threads(1)
    seq = tmp_path / "fist.h5"
    args = ["simulate", "--motion", "fist", "--frames", "2", "--voxel-size", "0.005", "--cameras", "6"]
    assert main([*args, "--resolution", "96", "--voxels", "hull", "--out", str(seq)]) == 0
    res = tmp_path / "res.h5"
    assert main(["track", str(seq), "--out", str(res), "--hull-aware", "--low-lag", "--digit-restarts"]) == 0
    r = read_result(res)
    assert r["attrs"]["hull_aware"] == 1 and r["attrs"]["digit_restarts"] == 1
    stored = json.loads(r["attrs"]["track"])  # every setting, as TrackConfig.to_dict
    assert stored["ecm"]["stop"] == "step" and stored["hull_aware"] and stored["recover"]
    err = mean_keypoint_error(r["keypoints"], read_sequence(seq).keypoints) * 1e3
    assert bool(torch.isfinite(err).all()) and float(err.mean()) < 10.0
    assert (r["quality"] > 0.4).all() and not r["lost"].any()  # the hull-aware fit's quality, stored
    capsys.readouterr()
    assert main(["track", str(seq), "--out", str(tmp_path / "r2.h5"), "--hull-aware", "--no-outliers"]) == 1
    assert "--hull-aware" in capsys.readouterr().err


def test_track_says_how_many_frames_are_lost(tmp_path, capsys):
    """A frame whose voxels lie 1 m from the hand: ``track --no-recover`` says it is lost, and the result file
    holds its low quality and the flag."""
    import dataclasses

    from torchhand import HandModel
    from torchhand.data import read_result, write_sequence
    from torchhand.data.pipeline import simulate_sequence
    from torchhand.hand import motions
    from torchhand.observe.simulate import SimulationConfig

    torch.set_num_threads(1)
    model = HandModel()
    seq = simulate_sequence(model, motions.wave(model, 50)[:4], SimulationConfig(voxel_size=0.006))
    points = seq.points.clone()
    points[2] += torch.tensor([1.0, 0.0, 0.0])
    write_sequence(tmp_path / "s.h5", dataclasses.replace(seq, points=points))
    assert main(["track", str(tmp_path / "s.h5"), "--out", str(tmp_path / "r.h5"), "--no-recover"]) == 0
    out = capsys.readouterr().out
    assert "1 of 4 frames lost: the fit is not where the voxels are (quality below 0.4)" in out
    r = read_result(tmp_path / "r.h5")
    assert r["lost"].tolist() == [False, False, True, False] and r["quality"][2] < 0.05
    assert (r["quality"][[0, 1, 3]] > 0.6).all()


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
    assert main(["track", str(tmp_path / "s.h5"), "--out", str(tmp_path / "r.h5"), "--init", "pose"]) == 1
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


# ------------------------------------------------------------------------------ issue 9: commands and inputs
SMALL = ["--motion", "open", "--cameras", "3", "--resolution", "32", "--voxel-size", "0.006"]


@pytest.fixture(scope="module")
def small_files(tmp_path_factory):
    """Sequence files of 2-3 frames: the default hand (cylinder voxels, labels) and a 0.85x hand; their hand files."""
    from torchhand.hand.shape import HandShape

    d = tmp_path_factory.mktemp("cli9")
    HandShape().scaled(0.85).save(d / "small.json")
    HandShape().save(d / "default.json")
    assert main(["simulate", *SMALL, "--frames", "2", "--out", str(d / "seq.h5")]) == 0  # warns: 32 px cut the hand
    args = ["--motion", "open", "--frames", "3", "--cameras", "2", "--resolution", "32", "--voxel-size", "0.005"]
    assert main(["simulate", *args, "--hand", str(d / "small.json"), "--out", str(d / "small.h5")]) == 0
    return d


def _copy(src, dst):
    dst.write_bytes(src.read_bytes())
    return dst


def _one_error_line(capsys, command: str, text: str) -> str:
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"torchhand {command}: error: ") and text in err, err
    return err


def test_item1_track_refuses_out_onto_input(small_files, tmp_path, capsys, monkeypatch):
    """``track s.h5 --out s.h5`` (also as ``./s.h5`` or through a symlink) used to replace the sequence with a
    result file and exit 0; now it is a one-line error and the file is untouched."""
    seq = _copy(small_files / "seq.h5", tmp_path / "s.h5")
    (tmp_path / "link.h5").symlink_to(seq)
    before = seq.read_bytes()
    monkeypatch.chdir(tmp_path)
    for out in ("s.h5", "./s.h5", str(seq), "link.h5"):
        assert main(["track", "s.h5", "--out", out]) == 1
        _one_error_line(capsys, "track", f"--out {out}: is the input file s.h5")
    assert main(["track", "link.h5", "--out", "s.h5"]) == 1
    _one_error_line(capsys, "track", "is the input file link.h5")
    assert seq.read_bytes() == before and sorted(os.listdir(tmp_path)) == ["link.h5", "s.h5"]


def test_item1_carve_refuses_out_onto_input(small_files, tmp_path, capsys, monkeypatch):
    seq = _copy(small_files / "seq.h5", tmp_path / "s.h5")
    (tmp_path / "link.h5").symlink_to(seq)
    before = seq.read_bytes()
    monkeypatch.chdir(tmp_path)
    for out in ("s.h5", "./s.h5", "link.h5"):
        assert main(["carve", "s.h5", "--out", out, "--voxel-size", "0.006"]) == 1
        _one_error_line(capsys, "carve", "is the input file s.h5; choose another --out path")
    assert seq.read_bytes() == before and sorted(os.listdir(tmp_path)) == ["link.h5", "s.h5"]


def test_item1_carve_in_place_keeps_the_rest_and_updates_the_metadata(small_files, tmp_path, capsys):
    """``carve --in-place`` rewrites the voxels only: silhouettes, cameras, ground truth and the hand stay; the
    metadata says ``voxels: hull`` with the new voxel size; the labels (of the old voxels) are dropped, and the
    command says so. ``carve --out`` updates the metadata the same way (it used to keep ``voxels: cylinders``)."""
    from torchhand.data import read_sequence

    seq = _copy(small_files / "seq.h5", tmp_path / "s.h5")
    old = read_sequence(seq)
    assert old.labels is not None and old.meta["voxels"] == "cylinders" and old.voxel_size == 0.006
    assert main(["carve", str(seq), "--in-place", "--voxel-size", "0.005"]) == 0
    out = capsys.readouterr().out
    assert f"carved {seq} in place" in out and "labels dropped: they label the old voxels" in out
    new = read_sequence(seq)
    assert new.labels is None and new.voxel_size == 0.005 and not torch.equal(new.mask.sum(1), old.mask.sum(1))
    assert new.meta == {**old.meta, "voxels": "hull"}  # the hand (hand_shape, side) kept
    for name in ("silhouettes", "pose", "keypoints", "cameras_K", "cameras_T_cam_world", "image_size"):
        assert torch.equal(getattr(new, name), getattr(old, name)), name
    assert new.param_names == old.param_names and os.listdir(tmp_path) == ["s.h5"]
    assert main(["carve", str(small_files / "seq.h5"), "--out", str(tmp_path / "c.h5"), "--voxel-size", "0.005"]) == 0
    assert read_sequence(tmp_path / "c.h5").meta["voxels"] == "hull"


def test_item2_outputs_are_checked_before_any_work(small_files, tmp_path, capsys, monkeypatch):
    """Every command that writes checks its output location first: under a regular file (a folder that cannot
    be created) it fails at once, naming the user's path (never a temporary file), and the computation (patched
    here to fail loudly) never starts. The tests run as root, where a chmod 0o555 folder stays writable, so the
    unwritable folder is one under an existing regular file; a chmod'ed folder is tried when not root."""
    import benchmarks.runner

    import torchhand.data.pipeline
    import torchhand.demo
    import torchhand.eval.evaluation
    import torchhand.hand.model

    def no_work(*args, **kwargs):
        raise AssertionError("the computation started before the output was checked")

    monkeypatch.setattr(torchhand.data.pipeline, "simulate_sequence", no_work)
    monkeypatch.setattr(torchhand.data.pipeline, "with_carved_voxels", no_work)
    monkeypatch.setattr(torchhand.data.pipeline, "load_for_tracking", no_work)
    monkeypatch.setattr(torchhand.eval.evaluation, "find_sequences", no_work)
    monkeypatch.setattr(torchhand.demo, "simulate_voxels", no_work)
    monkeypatch.setattr(benchmarks.runner, "bench", no_work)
    monkeypatch.setattr(torchhand.hand.model.HandModel, "load", no_work)
    (tmp_path / "afile").write_text("x")
    seq = str(small_files / "seq.h5")
    blocked = [str(tmp_path / "afile" / "sub")]
    if os.geteuid() != 0:
        (tmp_path / "ro").mkdir(mode=0o555)
        blocked.append(str(tmp_path / "ro"))
    for folder in blocked:
        commands = [
            ("simulate", ["simulate", *SMALL, "--frames", "2", "--out", f"{folder}/s.h5"], f"{folder}/s.h5"),
            ("carve", ["carve", seq, "--out", f"{folder}/c.h5"], f"{folder}/c.h5"),
            ("track", ["track", seq, "--out", f"{folder}/r.h5"], f"{folder}/r.h5"),
            ("eval", ["eval", seq, "--out", f"{folder}/report"], f"{folder}/report"),
            ("demo", ["demo", "--out", f"{folder}/demo"], f"{folder}/demo"),
            ("model", ["model", "--urdf-out", f"{folder}/h.urdf"], f"{folder}/h.urdf"),
            ("bench", ["bench", "--quick", "--out", f"{folder}/b"], f"{folder}/b"),
            ("bench", ["bench", "--quick", "--out", str(tmp_path), "--json", f"{folder}/b.json"], f"{folder}/b.json"),
        ]
        for command, argv, named in commands:
            assert main(argv) == 1, argv
            err = _one_error_line(capsys, command, named)
            assert ".tmp" not in err and ("is not a folder" in err or "cannot write in the folder" in err), err
    assert sorted(os.listdir(tmp_path)) == sorted(["afile"] + (["ro"] if os.geteuid() != 0 else []))


def test_item2_a_missing_folder_that_can_be_made_is_made(small_files, tmp_path, capsys):
    out = tmp_path / "new" / "deeper" / "r.h5"
    assert main(["track", str(small_files / "seq.h5"), "--out", str(out)]) == 0
    assert out.exists() and os.listdir(out.parent) == ["r.h5"]


def test_item5_files_record_the_hand_and_track_uses_it(small_files, tmp_path, capsys):
    """A file simulated with a 0.85x hand records it (the HandShape as JSON, the side); ``track`` without
    ``--hand`` uses it (the default hand, which it used before, is 9 mm off) and its result records it too."""
    from torchhand.data import read_result, read_sequence
    from torchhand.eval.metrics import mean_keypoint_error
    from torchhand.hand.shape import HandShape

    small = HandShape.load(small_files / "small.json")
    assert small.name == "default_x0.85"
    meta = read_sequence(small_files / "small.h5").meta
    assert meta["side"] == "right" and HandShape.from_dict(json.loads(meta["hand_shape"])) == small
    assert main(["track", str(small_files / "small.h5"), "--out", str(tmp_path / "r.h5")]) == 0
    r = read_result(tmp_path / "r.h5")
    assert HandShape.from_dict(json.loads(r["attrs"]["hand_shape"])) == small and r["attrs"]["side"] == "right"
    assert r["attrs"]["hand"] == "torchhand_right_default_x0.85"
    truth = read_sequence(small_files / "small.h5").keypoints
    assert mean_keypoint_error(r["keypoints"], truth).mean() < 0.002
    argv = ["track", str(small_files / "small.h5"), "--out", str(tmp_path / "d.h5")]
    assert main([*argv, "--hand", str(small_files / "default.json"), "--override-hand"]) == 0
    wrong = read_result(tmp_path / "d.h5")
    assert mean_keypoint_error(wrong["keypoints"], truth).mean() > 0.005


def test_item5_a_contradicting_hand_is_an_error_unless_overridden(small_files, tmp_path, capsys):
    from torchhand.data import read_result

    argv = ["track", str(small_files / "small.h5"), "--out", str(tmp_path / "r.h5")]
    assert main([*argv, "--side", "left"]) == 1
    _one_error_line(capsys, "track", "the file's hand is 'torchhand_right_default_x0.85' (right), the side asked for")
    assert main([*argv, "--hand", str(small_files / "default.json")]) == 1
    _one_error_line(capsys, "track", "of other dimensions (--override-hand to use it anyway)")
    assert main([*argv, "--hand", str(small_files / "small.json")]) == 0  # the same hand: fine
    assert main([*argv, "--side", "left", "--override-hand"]) == 0
    assert read_result(tmp_path / "r.h5")["attrs"]["side"] == "left"
    assert os.listdir(tmp_path) == ["r.h5"]


def test_item5_a_file_without_a_stored_hand_uses_the_default_with_a_notice(small_files, tmp_path, capsys):
    import h5py

    seq = _copy(small_files / "seq.h5", tmp_path / "old.h5")
    with h5py.File(seq, "a") as f:  # as torchhand wrote files before, or another writer
        del f.attrs["hand_shape"]
    assert main(["track", str(seq), "--out", str(tmp_path / "r.h5")]) == 0
    err = capsys.readouterr().err
    assert f"torchhand track: warning: {seq} records no hand: tracking it with the default right hand" in err


def test_item5_eval_tracks_each_file_with_its_own_hand(small_files, tmp_path, capsys):
    """Two files of two hands in one evaluation: each is tracked (in its own batch) with the hand it records."""
    report = tmp_path / "report"
    argv = ["eval", str(small_files / "seq.h5"), str(small_files / "small.h5"), "--out", str(report)]
    assert main([*argv, "--no-plots", "--voxel-size", "0.006", "--dtype", "float32"]) == 0
    rows = json.loads((report / "report.json").read_text())["sequences"]
    assert len(rows) == 2 and all(r["metrics"]["mean_mm"] < 2.5 for r in rows), rows
    assert main([*argv, "--no-plots", "--hand", str(small_files / "default.json")]) == 1
    _one_error_line(capsys, "eval", "small.h5: the file's hand is 'torchhand_right_default_x0.85'")


def test_item6_one_device_check_for_every_command():
    """The device check of every command is the one bench had (moved to torchhand.errors, not copied); the
    commands' one-line DeviceError without CUDA are cases of tests/test_bad_input.py (``*-cuda``)."""
    import benchmarks.timing

    import torchhand.errors

    assert benchmarks.timing.check_device is torchhand.errors.check_device


def test_nonsense_out_of_limit_poses_are_clamped_with_a_count(tmp_path, capsys):
    import numpy as np

    from torchhand.data import read_sequence
    from torchhand.hand.model import HandModel

    model = HandModel()
    poses = model.rest_pose(3).numpy().astype(np.float64)
    poses[1, 16] = 3.0  # middle MCP flexion far past its limit
    poses[1, 20] = -1.0
    np.save(tmp_path / "p.npy", poses)
    argv = ["simulate", "--poses", str(tmp_path / "p.npy"), "--cameras", "3", "--resolution", "32"]
    assert main([*argv, "--voxel-size", "0.006", "--out", str(tmp_path / "s.h5")]) == 0
    err = capsys.readouterr().err
    assert (
        f"torchhand simulate: warning: {tmp_path / 'p.npy'}: 1 of 3 frames have joint angles outside the hand's "
        "limits (2 values): clamped onto the limits"
    ) in err
    assert float(read_sequence(tmp_path / "s.h5").pose[1, 16]) == pytest.approx(float(model.upper[16]))


def test_nonsense_a_hand_leaving_the_images_is_counted(tmp_path, capsys):
    """32-pixel images of three cameras cut the open hand at the border in both frames (cameras 0 and 1)."""
    assert main(["simulate", *SMALL, "--frames", "2", "--out", str(tmp_path / "s.h5")]) == 0
    err = capsys.readouterr().err
    assert "warning: 2 of 2 frames: the hand is not wholly inside the image of camera(s) [0, 1]" in err


def test_nonsense_garbage_poses_get_our_own_message(tmp_path, capsys):
    import numpy as np

    np.save(tmp_path / "p.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    assert main(["simulate", "--poses", str(tmp_path / "p.npy"), "--out", str(tmp_path / "s.h5")]) == 1
    err = _one_error_line(capsys, "simulate", "not a NumPy array file (expected a .npy file of a (T, 27) float")
    assert "unsafely" not in err and "pickle" not in err


def test_nonsense_eval_lists_each_skipped_file_with_its_reason(small_files, tmp_path, capsys):
    bad = tmp_path / "bad.h5"
    bad.write_text("not hdf5")
    argv = ["eval", str(small_files / "seq.h5"), str(bad), "--out", str(tmp_path / "r"), "--no-plots"]
    assert main([*argv, "--voxel-size", "0.006"]) == 0
    out = capsys.readouterr().out
    assert ", 1 skipped" in out and f"skipped {bad}: FileFormatError: cannot be read as an HDF5 file" in out


def test_simulate_offers_the_librarys_motions():
    """``--motion``'s choices are written out (``--help`` imports no model code); they are the library's."""
    from torchhand.cli.simulate import MOTION_CHOICES
    from torchhand.hand.motions import MOTIONS

    assert tuple(MOTION_CHOICES) == MOTIONS
