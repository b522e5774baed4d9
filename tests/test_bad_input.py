"""The bad-input corpus (issue 9): every command, given a bad file, a bad flag or an output it must not write,
exits non-zero with exactly one line on stderr that names the problem: no traceback, no output file, no temporary
file, and its inputs untouched.

Each case runs ``torchhand.cli.main`` in-process on small inputs built once for the module (two frames, three
cameras of 32 pixels); every case fails before any computation, so the whole corpus takes seconds.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shlex
import warnings

import h5py
import numpy as np
import pytest
import torch

from tests.sequence_helpers import one_sequence
from torchhand.cli import main
from torchhand.data.pipeline import simulate_sequence
from torchhand.data.result import write_result
from torchhand.data.sequence import write_sequence
from torchhand.errors import TorchhandWarning
from torchhand.hand import motions
from torchhand.hand.model import HandModel
from torchhand.hand.shape import HandShape
from torchhand.observe.cameras import default_rig
from torchhand.observe.simulate import SimulationConfig

CUDA = torch.cuda.is_available()


def _edit(path, src, fn) -> None:
    path.write_bytes(src.read_bytes())
    with h5py.File(path, "a") as f:
        fn(f)


def _replace(f, name, data) -> None:
    del f[name]
    f.create_dataset(name, data=data)


def _set(f, name, index, value) -> None:
    data = f[name][()]
    data[index] = value
    f[name][...] = data


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    """A folder of good and bad inputs: sequence files, pose arrays, rigs and hands."""
    d = tmp_path_factory.mktemp("bad_inputs")
    model = HandModel()
    config = SimulationConfig(voxel_size=0.006, cameras=3, resolution=32)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", TorchhandWarning)  # the small images cut the hand: not what is tested here
        seq = simulate_sequence(model, motions.static(model, "open", 2), config)
    good = d / "seq.h5"
    write_sequence(good, seq)
    write_sequence(d / "points_only.h5", dataclasses.replace(seq, silhouettes=None))
    write_sequence(d / "no_pose.h5", dataclasses.replace(seq, pose=None, param_names=None))
    (d / "zero.h5").write_bytes(b"")
    (d / "text.h5").write_text("not an HDF5 file\n")
    (d / "truncated.h5").write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    _edit(d / "version2.h5", good, lambda f: f.attrs.__setitem__("version", 2))
    _edit(d / "format.h5", good, lambda f: f.attrs.__setitem__("format", "something.else"))
    _edit(d / "nan.h5", good, lambda f: _set(f, "points", (0, 0, 0), np.nan))
    _edit(d / "keypoints20.h5", good, lambda f: _replace(f, "keypoints", np.zeros((2, 20, 3), np.float32)))
    _edit(d / "pose_frames.h5", good, lambda f: _replace(f, "pose", np.zeros((3, 27), np.float32)))
    _edit(d / "no_mask.h5", good, lambda f: f.__delitem__("mask"))
    _edit(d / "labels16.h5", good, lambda f: _set(f, "labels", (0, 0), 16))
    _edit(d / "silhouettes2.h5", good, lambda f: _set(f, "silhouettes", (0, 0, 0, 0), 2))
    _edit(d / "focal0.h5", good, lambda f: _set(f, "cameras/K", (1, 0, 0), 0.0))
    _edit(d / "nonrigid.h5", good, lambda f: _set(f, "cameras/T_cam_world", (0, 0, 0), 2.0))
    _edit(d / "params.h5", good, lambda f: f.attrs.__setitem__("param_names", list(model.param_names)[::-1]))
    _edit(d / "bad_hand.h5", good, lambda f: f.attrs.__setitem__("hand_shape", "{not json"))
    _edit(d / "foreign.h5", good, lambda f: f.create_dataset("extra", data=np.zeros(3)))
    write_result(d / "result.h5", one_sequence(2), {"method": "exact", "hand": "default"})
    os.symlink(good, d / "link.h5")
    # pose arrays
    (d / "garbage.npy").write_bytes(b"\x93NUMPY garbage" * 4)
    np.save(d / "pickle.npy", np.array([{"pose": 1}], dtype=object), allow_pickle=True)
    np.save(d / "cols26.npy", np.zeros((3, 26)))
    np.save(d / "nan.npy", np.full((3, 27), np.nan))
    np.save(d / "empty.npy", np.zeros((0, 27)))
    np.save(d / "ints.npy", np.zeros((3, 27), dtype=np.int64))
    np.savez(d / "archive.npz", poses=np.zeros((3, 27)))
    np.save(d / "poses.npy", model.rest_pose(2).numpy())
    # rigs and hands
    (d / "rig_bad.json").write_text("{")
    rig = default_rig(3, resolution=32).to_dict()
    rig["K"][0][0][0] = 0.0
    (d / "rig_focal0.json").write_text(json.dumps(rig))
    (d / "bad.urdf").write_text("<robot>")
    (d / "bad_shape.json").write_text('{"format": "torchhand.shape", "lengths": [[1, 2]]}')
    HandShape().scaled(0.85).save(d / "scaled.json")
    (d / "hand.urdf").write_text(model.urdf)
    (d / "afile").write_text("a regular file, not a folder\n")
    (d / "empty_dir").mkdir()
    return d


SIM = "simulate --motion open --frames 2 --cameras 3 --resolution 32 --voxel-size 0.006"

#: (id, command line with {i} the inputs folder and {o} an empty output folder, text the error line must hold)
CASES = [
    # simulate: flags
    ("sim-cuda", f"{SIM} --device cuda --out {{o}}/s.h5", "torch sees no CUDA"),
    ("sim-device-name", f"{SIM} --device tpu --out {{o}}/s.h5", "device: expected 'cpu' or 'cuda'"),
    ("sim-wave-2-frames", "simulate --motion wave --frames 2 --out {o}/s.h5", "at least 5 frame"),
    ("sim-0-frames", "simulate --motion random --frames 0 --out {o}/s.h5", "at least 1 frame"),
    ("sim-jitter-negative", f"{SIM} --jitter -0.001 --out {{o}}/s.h5", "--jitter"),
    ("sim-outliers-negative", f"{SIM} --outliers -0.1 --out {{o}}/s.h5", "--outliers"),
    ("sim-outliers-2", f"{SIM} --outliers 2.0 --out {{o}}/s.h5", "--outliers: expected a number in [0, 1]"),
    ("sim-drop-1.5", f"{SIM} --drop 1.5 --out {{o}}/s.h5", "--drop"),
    ("sim-flip-negative", f"{SIM} --flip -0.1 --out {{o}}/s.h5", "--flip"),
    ("sim-erode-negative", f"{SIM} --erode -1 --out {{o}}/s.h5", "--erode"),
    ("sim-missing-camera-negative", f"{SIM} --missing-camera -1 --out {{o}}/s.h5", "--missing-camera"),
    ("sim-missing-camera-3-of-3", f"{SIM} --missing-camera 3 --out {{o}}/s.h5", "missing_camera"),
    ("sim-min-cameras-0", f"{SIM} --min-cameras 0 --out {{o}}/s.h5", "--min-cameras"),
    ("sim-min-cameras-4-of-3", f"{SIM} --min-cameras 4 --out {{o}}/s.h5", "min_cameras"),
    ("sim-voxel-size-1", f"{SIM} --voxel-size 1.0 --out {{o}}/s.h5", "--voxel-size"),
    ("sim-voxel-size-0", f"{SIM} --voxel-size 0 --out {{o}}/s.h5", "--voxel-size"),
    ("sim-voxel-size-nan", f"{SIM} --voxel-size nan --out {{o}}/s.h5", "--voxel-size"),
    ("sim-cameras-0", f"{SIM} --cameras 0 --out {{o}}/s.h5", "--cameras"),
    ("sim-resolution-0", f"{SIM} --resolution 0 --out {{o}}/s.h5", "--resolution"),
    ("sim-distance-negative", f"{SIM} --distance -0.4 --out {{o}}/s.h5", "--distance"),
    ("sim-frames-text", "simulate --frames many --out {o}/s.h5", "invalid int value"),
    ("sim-voxels-choice", "simulate --voxels blobs --out {o}/s.h5", "invalid choice"),
    ("sim-unknown-flag", "simulate --bogus 1 --out {o}/s.h5", "unrecognized arguments"),
    ("sim-no-out", "simulate --frames 5", "--out"),
    # simulate: files
    ("sim-poses-missing", "simulate --poses {i}/missing.npy --out {o}/s.h5", "no such file"),
    ("sim-poses-garbage", "simulate --poses {i}/garbage.npy --out {o}/s.h5", "not a NumPy array file"),
    ("sim-poses-pickle", "simulate --poses {i}/pickle.npy --out {o}/s.h5", "not a NumPy array file"),
    ("sim-poses-text", "simulate --poses {i}/text.h5 --out {o}/s.h5", "not a NumPy array file"),
    ("sim-poses-26-columns", "simulate --poses {i}/cols26.npy --out {o}/s.h5", "expected shape (T 27)"),
    ("sim-poses-nan", "simulate --poses {i}/nan.npy --out {o}/s.h5", "NaN"),
    ("sim-poses-no-frame", "simulate --poses {i}/empty.npy --out {o}/s.h5", "at least one frame"),
    ("sim-poses-integers", "simulate --poses {i}/ints.npy --out {o}/s.h5", "floating-point"),
    ("sim-poses-npz", "simulate --poses {i}/archive.npz --out {o}/s.h5", ".npz archive"),
    ("sim-poses-folder", "simulate --poses {i}/empty_dir --out {o}/s.h5", "is a folder"),
    ("sim-rig-bad-json", "simulate --poses {i}/poses.npy --rig {i}/rig_bad.json --out {o}/s.h5", "not valid JSON"),
    ("sim-rig-focal-0", "simulate --poses {i}/poses.npy --rig {i}/rig_focal0.json --out {o}/s.h5", "focal"),
    ("sim-hand-bad-urdf", f"{SIM} --hand {{i}}/bad.urdf --out {{o}}/s.h5", "URDF"),
    ("sim-hand-bad-shape", f"{SIM} --hand {{i}}/bad_shape.json --out {{o}}/s.h5", "bad_shape.json"),
    # simulate: outputs
    ("sim-out-onto-poses", "simulate --poses {i}/poses.npy --out {i}/poses.npy", "is the input file"),
    ("sim-out-onto-rig", "simulate --poses {i}/poses.npy --rig {i}/rig_bad.json --out {i}/rig_bad.json", "input"),
    ("sim-out-under-a-file", f"{SIM} --out {{i}}/afile/s.h5", "is not a folder"),
    ("sim-out-is-a-folder", f"{SIM} --out {{i}}/empty_dir", "is a folder"),
    # carve
    ("carve-out-onto-input", "carve {i}/seq.h5 --out {i}/seq.h5", "is the input file"),
    ("carve-out-via-symlink", "carve {i}/link.h5 --out {i}/seq.h5", "is the input file"),
    ("carve-out-dot-slash", "carve {i}/seq.h5 --out {i}/./seq.h5", "is the input file"),
    ("carve-no-destination", "carve {i}/seq.h5", "--out --in-place is required"),
    ("carve-two-destinations", "carve {i}/seq.h5 --out {o}/c.h5 --in-place", "not allowed with"),
    ("carve-zero-bytes", "carve {i}/zero.h5 --out {o}/c.h5", "cannot be read as an HDF5 file"),
    ("carve-not-hdf5", "carve {i}/text.h5 --out {o}/c.h5", "cannot be read as an HDF5 file"),
    ("carve-truncated", "carve {i}/truncated.h5 --out {o}/c.h5", "truncated.h5"),
    ("carve-missing", "carve {i}/missing.h5 --out {o}/c.h5", "no such file"),
    ("carve-a-result-file", "carve {i}/result.h5 --out {o}/c.h5", "'format' is 'torchhand.result'"),
    ("carve-no-silhouettes", "carve {i}/points_only.h5 --out {o}/c.h5", "no /silhouettes to carve"),
    ("carve-voxel-size-1", "carve {i}/seq.h5 --out {o}/c.h5 --voxel-size 1.0", "--voxel-size"),
    ("carve-min-cameras-0", "carve {i}/seq.h5 --out {o}/c.h5 --min-cameras 0", "--min-cameras"),
    ("carve-dilate-negative", "carve {i}/seq.h5 --out {o}/c.h5 --dilate -2", "--dilate"),
    ("carve-cuda", "carve {i}/seq.h5 --out {o}/c.h5 --device cuda", "torch sees no CUDA"),
    ("carve-in-place-foreign-data", "carve {i}/foreign.h5 --in-place", "/extra"),
    ("carve-out-under-a-file", "carve {i}/seq.h5 --out {i}/afile/c.h5", "is not a folder"),
    # track: outputs and flags
    ("track-out-onto-input", "track {i}/seq.h5 --out {i}/seq.h5", "is the input file"),
    ("track-out-via-symlink", "track {i}/seq.h5 --out {i}/link.h5", "is the input file"),
    ("track-out-onto-hand", "track {i}/seq.h5 --hand {i}/hand.urdf --out {i}/hand.urdf", "is the input file"),
    ("track-out-under-a-file", "track {i}/seq.h5 --out {i}/afile/r.h5", "is not a folder"),
    ("track-cuda", "track {i}/seq.h5 --out {o}/r.h5 --device cuda", "torch sees no CUDA"),
    ("track-voxel-size-1", "track {i}/seq.h5 --out {o}/r.h5 --voxel-size 1", "--voxel-size"),
    ("track-method-choice", "track {i}/seq.h5 --out {o}/r.h5 --method fast", "invalid choice"),
    # track: files
    ("track-missing", "track {i}/missing.h5 --out {o}/r.h5", "no such file"),
    ("track-zero-bytes", "track {i}/zero.h5 --out {o}/r.h5", "zero.h5"),
    ("track-truncated", "track {i}/truncated.h5 --out {o}/r.h5", "truncated.h5"),
    ("track-version-2", "track {i}/version2.h5 --out {o}/r.h5", "unsupported version 2"),
    ("track-other-format", "track {i}/format.h5 --out {o}/r.h5", "'something.else'"),
    ("track-nan-points", "track {i}/nan.h5 --out {o}/r.h5", "1 NaN"),
    ("track-keypoints-shape", "track {i}/keypoints20.h5 --out {o}/r.h5", "/keypoints: expected shape"),
    ("track-pose-frames", "track {i}/pose_frames.h5 --out {o}/r.h5", "/pose: expected shape"),
    ("track-no-mask", "track {i}/no_mask.h5 --out {o}/r.h5", "/mask is missing"),
    ("track-labels-16", "track {i}/labels16.h5 --out {o}/r.h5", "/labels: expected segment indices in [-1, 15]"),
    ("track-silhouette-2", "track {i}/silhouettes2.h5 --out {o}/r.h5", "/silhouettes: expected values"),
    ("track-focal-0", "track {i}/focal0.h5 --out {o}/r.h5", "positive focal lengths"),
    ("track-non-rigid", "track {i}/nonrigid.h5 --out {o}/r.h5", "rotation block"),
    ("track-param-names", "track {i}/params.h5 --out {o}/r.h5", "'param_names' is not the hand model's"),
    ("track-bad-stored-hand", "track {i}/bad_hand.h5 --out {o}/r.h5", "'hand_shape' is not a usable hand"),
    ("track-no-pose", "track {i}/no_pose.h5 --init pose --out {o}/r.h5", "no /pose ground truth"),
    ("track-a-result-file", "track {i}/result.h5 --out {o}/r.h5", "'format' is 'torchhand.result'"),
    # track: the wrong hand
    ("track-other-side", "track {i}/seq.h5 --out {o}/r.h5 --side left", "the side asked for is left"),
    ("track-other-hand", "track {i}/seq.h5 --out {o}/r.h5 --hand {i}/scaled.json", "of other dimensions"),
    ("track-bad-hand-file", "track {i}/seq.h5 --out {o}/r.h5 --hand {i}/bad.urdf", "URDF"),
    # eval
    ("eval-out-onto-input-folder", "eval {i} --out {i}", "is the input folder"),
    ("eval-out-onto-input-file", "eval {i}/seq.h5 --out {i}/seq.h5", "is the input file"),
    ("eval-out-is-a-file", "eval {i}/seq.h5 --out {i}/afile", "exists and is not a folder"),
    ("eval-out-under-a-file", "eval {i}/seq.h5 --out {i}/afile/report", "is not a folder"),
    ("eval-cuda", "eval {i}/seq.h5 --out {o}/report --device cuda", "torch sees no CUDA"),
    ("eval-missing-input", "eval {i}/missing.h5 --out {o}/report", "missing.h5"),
    ("eval-empty-folder", "eval {i}/empty_dir --out {o}/report", "holds no *.h5"),
    ("eval-nothing-usable", "eval {i}/zero.h5 {i}/text.h5 --out {o}/report", "none of the 2 sequence files"),
    ("eval-batch-size-negative", "eval {i}/seq.h5 --out {o}/report --batch-size -1", "--batch-size"),
    ("eval-voxel-size-1", "eval {i}/seq.h5 --out {o}/report --voxel-size 1", "--voxel-size"),
    ("eval-dtype-choice", "eval {i}/seq.h5 --out {o}/report --dtype float16", "invalid choice"),
    ("eval-other-side", "eval {i}/seq.h5 --out {o}/report --side left", "the side asked for is left"),
    # demo
    ("demo-cuda", "demo --out {o}/demo --device cuda", "torch sees no CUDA"),
    ("demo-frames-4", "demo --out {o}/demo --frames 4", "--frames"),
    ("demo-cameras-1", "demo --out {o}/demo --cameras 1", "--cameras"),
    ("demo-voxel-size-1", "demo --out {o}/demo --voxel-size 1", "--voxel-size"),
    ("demo-out-is-a-file", "demo --out {i}/afile", "exists and is not a folder"),
    ("demo-out-under-a-file", "demo --out {i}/afile/demo", "is not a folder"),
    # model
    ("model-bad-urdf", "model --hand {i}/bad.urdf", "URDF"),
    ("model-missing-shape", "model --hand {i}/missing.json", "missing.json"),
    ("model-urdf-out-under-a-file", "model --urdf-out {i}/afile/h.urdf", "is not a folder"),
    ("model-urdf-out-onto-hand", "model --hand {i}/hand.urdf --urdf-out {i}/hand.urdf", "is the input file"),
    ("model-urdf-out-is-a-folder", "model --urdf-out {i}/empty_dir", "is a folder"),
    # bench
    ("bench-cuda", "bench --quick --device cuda --out {o}/b", "torch sees no CUDA"),
    ("bench-unknown-suite", "bench --quick --suite fastest --out {o}/b", "unknown suite 'fastest'"),
    ("bench-json-under-a-file", "bench --quick --suite model --json {i}/afile/b.json --out {o}/b", "not a folder"),
    ("bench-out-under-a-file", "bench --quick --suite model --out {i}/afile/b", "is not a folder"),
    ("bench-threads-negative", "bench --quick --suite model --threads -1 --out {o}/b", "threads"),
    # no command at all
    ("unknown-command", "fly --out {o}/x", "invalid choice: 'fly'"),
]
CASES = [c for c in CASES if not (CUDA and "cuda" in c[0])]


def _snapshot(folder) -> dict[str, tuple[int, int]]:
    """Every entry under ``folder`` (hidden temporary files included) with its size and modification time."""
    out = {}
    for root, dirs, files in os.walk(folder):
        for name in dirs + files:
            p = os.path.join(root, name)
            st = os.lstat(p)
            out[os.path.relpath(p, folder)] = (st.st_size, st.st_mtime_ns)
    return out


def test_the_corpus_is_large_and_covers_every_command():
    assert len(CASES) >= 60 and len({c[0] for c in CASES}) == len(CASES)
    commands = {c[1].split()[0] for c in CASES}
    assert {"simulate", "carve", "track", "eval", "demo", "model", "bench"} <= commands


@pytest.mark.parametrize(("argv", "expected"), [pytest.param(a, e, id=i) for i, a, e in CASES])
def test_bad_input_gives_one_line_and_writes_nothing(inputs, tmp_path, capsys, argv, expected):
    out = tmp_path / "out"
    out.mkdir()
    before = _snapshot(inputs)
    try:
        code = main(shlex.split(argv.format(i=inputs, o=out)))
    except SystemExit as e:  # argparse's usage errors
        code = e.code
    captured = capsys.readouterr()
    lines = captured.err.splitlines()
    assert code not in (0, None)
    assert len(lines) == 1, captured.err
    assert ": error: " in lines[0] and expected in lines[0], lines[0]
    assert "Traceback" not in captured.err + captured.out
    assert _snapshot(out) == {}, "an output (or temporary) file was written"
    assert _snapshot(inputs) == before, "an input was changed"
