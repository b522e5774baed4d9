"""Tests of torchhand.data.sequence: exact round trips, validation of bad files and data, the rig property."""

from __future__ import annotations

import h5py
import numpy as np
import pytest
import torch

from tests.sequence_helpers import PARAM_NAMES, assert_same, listing, make_sequence, write_valid
from torchhand.data.dataset import SequenceDataset
from torchhand.data.sequence import SequenceData, read_sequence, read_sequence_frame, write_sequence
from torchhand.errors import FileFormatError, TorchhandError
from torchhand.observe.cameras import Cameras, default_rig

# ------------------------------------------------------------------------------------- round trips


def test_sequence_round_trip_exact(tmp_path):
    seq = make_sequence()
    path = tmp_path / "seq.h5"
    write_sequence(path, seq)
    back = read_sequence(path)
    assert back.num_frames == 4
    assert back.cameras_K.dtype == torch.float32 and back.labels.dtype == torch.long
    assert back.silhouettes.dtype == torch.uint8 and back.mask.dtype == torch.bool
    assert_same(seq, back)
    assert listing(tmp_path) == ["seq.h5"]
    with h5py.File(path) as f:
        assert f.attrs["format"] == "torchhand.sequence" and f.attrs["version"] == 1
        assert f["labels"].dtype == np.int8 and f["points"].attrs["voxel_size"] == 0.003
        for name in ("silhouettes", "points", "mask", "labels", "pose", "keypoints"):
            assert f[name].chunks == (1, *f[name].shape[1:]), name
            assert f[name].compression == "gzip", name


def test_round_trip_variants(tmp_path):
    # Silhouettes only, no ground truth.
    seq = make_sequence(points=False)
    seq.pose = seq.keypoints = seq.param_names = None
    write_sequence(tmp_path / "a.h5", seq)
    assert_same(seq, read_sequence(tmp_path / "a.h5"))
    # Voxels only, no cameras (C = 0), float64 and numpy input is stored as float32.
    seq = make_sequence(C=0, silhouettes=False)
    seq.points = seq.points.double().numpy()
    write_sequence(tmp_path / "b.h5", seq)
    back = read_sequence(tmp_path / "b.h5")
    assert back.cameras_K.shape == (0, 3, 3) and back.points.dtype == torch.float32
    assert torch.equal(back.points, torch.from_numpy(seq.points).float())


def test_frame_selection(tmp_path):
    seq = write_valid(tmp_path / "s.h5", T=6)
    for frames in ([4, 1, 1, 5], slice(1, 5), slice(None, None, 2), 3, -1, range(2, 4), []):
        idx = np.arange(6)[frames]
        back = read_sequence(tmp_path / "s.h5", frames=frames)
        idx = np.atleast_1d(idx)
        assert back.num_frames == len(idx)
        for name in ("silhouettes", "points", "mask", "labels", "pose", "keypoints"):
            assert torch.equal(getattr(back, name), getattr(seq, name)[torch.as_tensor(idx, dtype=torch.long)])
    with pytest.raises(IndexError):
        read_sequence(tmp_path / "s.h5", frames=[6])


def test_read_sequence_frame(tmp_path):
    seq = write_valid(tmp_path / "s.h5")
    item = read_sequence_frame(tmp_path / "s.h5", 2)
    assert set(item) == {"silhouettes", "points", "mask", "labels", "pose", "keypoints"}
    with h5py.File(tmp_path / "s.h5", "r") as f:
        again = read_sequence_frame(f, -2)
    for name, x in item.items():
        assert torch.equal(x, getattr(seq, name)[2]) and torch.equal(again[name], x)
    with pytest.raises(IndexError):
        read_sequence_frame(tmp_path / "s.h5", 4)


# ------------------------------------------------------------------------------- write validation


@pytest.mark.parametrize(
    ("change", "match"),
    [
        (lambda s: setattr(s, "points", None) or setattr(s, "silhouettes", None), "neither"),
        (lambda s: s.silhouettes.__setitem__((0, 0, 0, 0), 2), r"silhouettes.*\{0, 1\}"),
        (lambda s: setattr(s, "pose", s.pose[:3]), r"pose.*T = 4"),
        (lambda s: setattr(s, "points", s.points.long()), "points.*floating"),
        (lambda s: setattr(s, "mask", None), "mask is required"),
        (lambda s: setattr(s, "voxel_size", None), "voxel_size"),
        (lambda s: s.points.__setitem__((1, 2, 0), float("nan")), "points.*NaN"),
        (lambda s: setattr(s, "param_names", PARAM_NAMES[:5]), "param_names"),
        (lambda s: setattr(s, "keypoints", s.keypoints[:, :20]), r"keypoints.*\(T 21 3\)"),
        (lambda s: setattr(s, "labels", s.labels + 200), r"labels.*\[-1, 15\]"),
        (lambda s: setattr(s, "labels", s.labels.clamp(max=15) + 1), r"labels.*\[-1, 15\], got \[0, 16\]"),
        (lambda s: setattr(s, "cameras_K", s.cameras_K[:1]), r"C = 1"),
        (lambda s: s.meta.__setitem__("format", "x"), "reserved"),
        (lambda s: s.meta.__setitem__("bad", [1, 2]), "string or a number"),
    ],
)
def test_write_rejects_bad_sequence(tmp_path, change, match):
    seq = make_sequence()
    change(seq)
    with pytest.raises(FileFormatError, match=match):
        write_sequence(tmp_path / "s.h5", seq)
    assert listing(tmp_path) == []


# -------------------------------------------------------------------------------- read validation


def edit(path, fn):
    with h5py.File(path, "a") as f:
        fn(f)


def replace(f, name, data):
    del f[name]
    f.create_dataset(name, data=data)


@pytest.mark.parametrize(
    ("fn", "match"),
    [
        (lambda f: f.__delitem__("cameras/K"), "required dataset /cameras/K is missing"),
        (lambda f: f.__delitem__("mask"), "required dataset /mask is missing"),
        (lambda f: f.attrs.__setitem__("format", "other.format"), "'format' is 'other.format'"),
        (lambda f: f.attrs.__delitem__("format"), "'format' is missing"),
        (lambda f: f.attrs.__setitem__("version", 2), "unsupported version 2"),
        (
            lambda f: replace(f, "points", f["points"][()].astype(np.float64)),
            "/points: expected dtype float32",
        ),
        (lambda f: replace(f, "labels", f["labels"][()].astype(np.int64)), "/labels: expected dtype int8"),
        (lambda f: replace(f, "pose", np.zeros((5, 27), np.float32)), r"/pose: expected shape .*T = 4"),
        (lambda f: replace(f, "keypoints", np.zeros((4, 20, 3), np.float32)), r"/keypoints: expected shape"),
        (lambda f: replace(f, "silhouettes", f["silhouettes"][()] * 3), r"/silhouettes: expected values in"),
        (lambda f: f["points"].__setitem__((0, 0, 0), np.nan), "/points: expected finite values, got 1 NaN"),
        (lambda f: f["points"].attrs.__delitem__("voxel_size"), "voxel_size"),
        (lambda f: f.attrs.__delitem__("param_names"), "param_names"),
        (lambda f: f["cameras/image_size"].__setitem__(0, 0), "image_size: expected positive"),
        (lambda f: [f.__delitem__("points"), f.__delitem__("silhouettes")], "neither"),
    ],
)
def test_read_rejects_bad_file(tmp_path, fn, match):
    path = tmp_path / "s.h5"
    write_valid(path)
    edit(path, fn)
    with pytest.raises(FileFormatError, match=match) as info:
        read_sequence(path)
    assert str(path) in str(info.value)


def _set(f, name, index, value):
    data = f[name][()]
    data[index] = value
    f[name][...] = data


@pytest.mark.parametrize(
    ("fn", "match"),
    [
        (lambda f: _set(f, "labels", (0, 0), 16), r"/labels: expected segment indices in \[-1, 15\], got \[-1, 16\]"),
        (
            lambda f: _set(f, "cameras/K", (1, 0, 0), 0.0),
            r"/cameras: K: expected positive focal lengths.*camera\(s\) \[1\]",
        ),
        (lambda f: _set(f, "cameras/K", (0, 1, 1), -500.0), "positive focal lengths"),
        (lambda f: _set(f, "cameras/T_cam_world", (0, 0, 0), 2.0), r"/cameras: T_cam_world: expected a rotation"),
        (lambda f: _set(f, "cameras/T_cam_world", (1, 3, 0), 1.0), "bottom row"),
    ],
)
def test_nonsense_read_rejects_labels_and_cameras_naming_the_file(tmp_path, fn, match):
    """Labels above 15, a zero (or negative) focal length and a non-rigid T_cam_world used to pass read_sequence and
    fail later without the file's name; they are rejected on read (and on write) naming it."""
    path = tmp_path / "s.h5"
    seq = write_valid(path)
    seq.labels[0, 0] = -1
    write_sequence(path, seq)
    edit(path, fn)
    with pytest.raises(FileFormatError, match=match) as info:
        read_sequence(path)
    assert str(info.value).startswith(f"{path}: ")
    bad = read_sequence_unchecked(path)
    with pytest.raises(FileFormatError, match=match.split(": ", 1)[-1][:20]):
        write_sequence(tmp_path / "again.h5", bad)
    assert not (tmp_path / "again.h5").exists()


def read_sequence_unchecked(path) -> SequenceData:
    """The datasets of a sequence file as they are, without the reader's checks."""
    with h5py.File(path) as f:
        get = {k: torch.from_numpy(f[k][()]) for k in ("silhouettes", "points", "mask", "pose", "keypoints")}
        return SequenceData(
            cameras_K=torch.from_numpy(f["cameras/K"][()]),
            cameras_T_cam_world=torch.from_numpy(f["cameras/T_cam_world"][()]),
            image_size=torch.from_numpy(f["cameras/image_size"][()]),
            labels=torch.from_numpy(f["labels"][()]).long(),
            voxel_size=0.003,
            param_names=list(PARAM_NAMES),
            **get,
        )


def test_reads_attributes_written_by_other_tools(tmp_path):
    path = tmp_path / "s.h5"
    seq = write_valid(path)
    edit(path, lambda f: f.attrs.__setitem__("param_names", np.array(PARAM_NAMES, dtype="S16")))
    edit(path, lambda f: f.attrs.__setitem__("format", np.bytes_(b"torchhand.sequence")))
    back = read_sequence(path)
    assert back.param_names == PARAM_NAMES
    assert_same(seq, back)


def test_read_rejects_non_hdf5_and_truncated(tmp_path):
    bad = tmp_path / "text.h5"
    bad.write_text("not an hdf5 file\n")
    with pytest.raises(FileFormatError, match="text.h5"):
        read_sequence(bad)
    path = tmp_path / "s.h5"
    write_valid(path, T=20, N=500)
    size = path.stat().st_size
    with open(path, "r+b") as fh:
        fh.truncate(size // 2)
    with pytest.raises(FileFormatError, match="s.h5"):
        read_sequence(path)
    with pytest.raises(FileFormatError):
        SequenceDataset([path])
    with pytest.raises(FileNotFoundError):
        read_sequence(tmp_path / "missing.h5")


# ----------------------------------------------------------------------------------------- cameras


def test_cameras_property_is_the_rig(tmp_path):
    rig = default_rig(3, resolution=32)
    seq = make_sequence(C=3, H=32, W=32)
    seq.cameras_K, seq.cameras_T_cam_world = rig.K.float(), rig.T_cam_world.float()
    write_sequence(tmp_path / "s.h5", seq)
    cams = read_sequence(tmp_path / "s.h5").cameras
    assert isinstance(cams, Cameras) and cams.num_cameras == 3 and cams.image_size == (32, 32)
    assert torch.equal(cams.K, rig.K.float()) and torch.equal(cams.T_cam_world, rig.T_cam_world.float())
    x = torch.tensor([[0.01, -0.02, 0.03]])
    torch.testing.assert_close(cams.project(x), rig.to(dtype=torch.float32).project(x))


def test_cameras_property_without_cameras_or_with_a_bad_rig():
    assert make_sequence(C=0, silhouettes=False).cameras is None
    seq = make_sequence(C=2)  # make_sequence's rotations are identities: a valid rig
    assert seq.cameras.num_cameras == 2
    seq.cameras_K = seq.cameras_K.clone()
    seq.cameras_K[1, 0, 0] = 0.0
    with pytest.raises(TorchhandError, match="focal"):
        _ = seq.cameras


def test_sequence_data_is_not_the_abc():
    import collections.abc

    assert not issubclass(SequenceData, collections.abc.Sequence)
