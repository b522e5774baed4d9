"""Tests of torchhand.data.io: exact round trips, validation of bad files, atomic writes, the frame Dataset."""

from __future__ import annotations

import os
import pickle

import h5py
import numpy as np
import pytest
import torch

import torchhand.data.io as thio
from torchhand.data.io import (
    Sequence,
    SequenceDataset,
    collate_padded,
    read_result,
    read_sequence,
    read_sequence_frame,
    write_result,
    write_sequence,
)
from torchhand.errors import FileFormatError, ShapeError

PARAM_NAMES = [f"theta_{i}" for i in range(24)] + ["c_x", "c_y", "c_z"]
FIELDS = (
    "cameras_K",
    "cameras_T_cam_world",
    "image_size",
    "silhouettes",
    "points",
    "mask",
    "labels",
    "pose",
    "keypoints",
)


def make_sequence(T=4, N=30, C=2, H=6, W=8, seed=0, silhouettes=True, points=True) -> Sequence:
    g = torch.Generator().manual_seed(seed)
    K = torch.tensor([[500.0, 0, W / 2], [0, 500.0, H / 2], [0, 0, 1]]).expand(C, 3, 3).clone()
    Tcw = torch.eye(4).expand(C, 4, 4).clone()
    Tcw[:, :3, 3] = torch.randn(C, 3, generator=g)
    seq = Sequence(
        cameras_K=K,
        cameras_T_cam_world=Tcw,
        image_size=torch.tensor([H, W]),
        pose=torch.randn(T, 27, generator=g),
        keypoints=torch.randn(T, 21, 3, generator=g) * 0.05,
        param_names=list(PARAM_NAMES),
        meta={"hand": "right", "source": "simulated", "seed": seed, "noise": 0.5},
    )
    if silhouettes:
        seq.silhouettes = (torch.rand(T, C, H, W, generator=g) > 0.5).to(torch.uint8)
    if points:
        seq.points = torch.randn(T, N, 3, generator=g) * 0.05
        seq.mask = torch.rand(T, N, generator=g) > 0.2
        seq.labels = torch.randint(-1, 16, (T, N), generator=g)
        seq.voxel_size = 0.003
    return seq


def assert_same(a: Sequence, b: Sequence) -> None:
    for name in FIELDS:
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None), name
        if x is not None:
            assert x.dtype == y.dtype and torch.equal(x, y), name
    assert a.voxel_size == b.voxel_size and a.param_names == b.param_names and a.meta == b.meta


def listing(folder) -> list[str]:
    return sorted(os.listdir(folder))


def write_valid(path, **kw) -> Sequence:
    seq = make_sequence(**kw)
    write_sequence(path, seq)
    return seq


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


def test_result_round_trip(tmp_path):
    g = torch.Generator().manual_seed(0)
    T = 5
    pose, kp = torch.randn(T, 27, generator=g), torch.randn(T, 21, 3, generator=g)
    loglik = torch.randn(T, generator=g)
    loglik[3] = -torch.inf  # a failed frame
    it = torch.tensor([3, 7, 12, 50, 4], dtype=torch.int32)
    conv = torch.tensor([True, True, False, False, True])
    attrs = {"method": "ecm", "hand": "right", "sequence": "seq.h5", "tol": 1e-4, "max_iter": 50}
    write_result(tmp_path / "r.h5", pose, kp, loglik, it, conv, attrs)
    res = read_result(tmp_path / "r.h5")
    for name, x in (
        ("pose", pose),
        ("keypoints", kp),
        ("loglik", loglik),
        ("iterations", it),
        ("converged", conv),
    ):
        assert res[name].dtype == x.dtype and torch.equal(res[name], x), name
    assert res["attrs"] == attrs
    with h5py.File(tmp_path / "r.h5") as f:
        assert f.attrs["format"] == "torchhand.result" and f["pose"].chunks == (1, 27)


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
        (lambda s: setattr(s, "labels", s.labels + 200), r"labels.*\[-1, 127\]"),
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


def test_write_result_rejects_bad_data(tmp_path):
    T = 3
    good = dict(
        pose=torch.zeros(T, 27),
        keypoints=torch.zeros(T, 21, 3),
        loglik=torch.zeros(T),
        iterations=torch.zeros(T, dtype=torch.int32),
        converged=torch.ones(T, dtype=torch.bool),
        attrs={"method": "ecm", "hand": "h"},
    )
    cases = [
        ("attrs", {"method": "ecm"}, "hand"),
        ("loglik", torch.tensor([0.0, float("nan"), 0.0]), "loglik.*NaN"),
        ("iterations", torch.zeros(T), "iterations.*integer"),
        ("converged", torch.ones(T + 1, dtype=torch.bool), "converged.*T = 3"),
        ("pose", torch.zeros(T, 26), "pose"),
    ]
    for key, value, match in cases:
        kw = dict(good, **{key: value})
        with pytest.raises(FileFormatError, match=match):
            write_result(tmp_path / "r.h5", **kw)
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


def test_read_result_rejects_sequence_file(tmp_path):
    write_valid(tmp_path / "s.h5")
    with pytest.raises(FileFormatError, match="'format' is 'torchhand.sequence'"):
        read_result(tmp_path / "s.h5")
    write_result(
        tmp_path / "r.h5",
        torch.zeros(2, 27),
        torch.zeros(2, 21, 3),
        torch.zeros(2),
        torch.zeros(2, dtype=torch.int32),
        torch.zeros(2, dtype=torch.bool),
        {"method": "m", "hand": "h"},
    )
    edit(tmp_path / "r.h5", lambda f: replace(f, "iterations", np.zeros(2, np.int64)))
    with pytest.raises(FileFormatError, match="/iterations: expected dtype int32"):
        read_result(tmp_path / "r.h5")


# -------------------------------------------------------------------------------------- atomicity


def empty_result(T: int) -> dict:
    return dict(
        pose=torch.zeros(T, 27),
        keypoints=torch.zeros(T, 21, 3),
        loglik=torch.zeros(T),
        iterations=torch.zeros(T, dtype=torch.int32),
        converged=torch.zeros(T, dtype=torch.bool),
        attrs={"method": "m", "hand": "h"},
    )


def failing_after(n: int, monkeypatch):
    real = thio._create_dataset
    calls = {"n": 0}

    def create(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] > n:
            raise RuntimeError("disk full (simulated)")
        return real(*args, **kwargs)

    monkeypatch.setattr(thio, "_create_dataset", create)
    return calls


def test_interrupted_write_leaves_nothing(tmp_path, monkeypatch):
    calls = failing_after(4, monkeypatch)  # cameras and silhouettes written, then a failure
    with pytest.raises(RuntimeError, match="simulated"):
        write_sequence(tmp_path / "s.h5", make_sequence())
    assert calls["n"] == 5
    assert listing(tmp_path) == []


def test_failed_overwrite_keeps_existing_target(tmp_path, monkeypatch):
    path = tmp_path / "s.h5"
    original = write_valid(path, seed=1)
    before = path.read_bytes()
    # A validation failure writes nothing ...
    bad = make_sequence(seed=2)
    bad.pose[0, 0] = float("nan")
    with pytest.raises(FileFormatError):
        write_sequence(path, bad)
    # ... and a failure half-way leaves the old file.
    failing_after(6, monkeypatch)
    with pytest.raises(RuntimeError):
        write_sequence(path, make_sequence(seed=2))
    with pytest.raises(RuntimeError):
        write_result(path, **empty_result(2))
    assert listing(tmp_path) == ["s.h5"]
    assert path.read_bytes() == before
    assert_same(original, read_sequence(path))


def test_temporary_file_is_hidden_next_to_target(tmp_path, monkeypatch):
    seen = []
    real = thio._create_dataset

    def spy(group, *args, **kwargs):
        seen.append(group.file.filename)
        return real(group, *args, **kwargs)

    monkeypatch.setattr(thio, "_create_dataset", spy)
    write_sequence(tmp_path / "s.h5", make_sequence())
    name = os.path.basename(seen[0])
    assert os.path.dirname(seen[0]) == str(tmp_path) and name.startswith(".s.h5.tmp-")
    assert listing(tmp_path) == ["s.h5"]


# ----------------------------------------------------------------------------------------- dataset


@pytest.fixture
def two_files(tmp_path):
    a = write_valid(tmp_path / "a.h5", T=5, N=30, seed=3)
    b = write_valid(tmp_path / "b.h5", T=3, N=45, seed=4)
    (tmp_path / "notes.txt").write_text("ignored")
    return tmp_path, [a, b]


def test_dataset_items(two_files):
    folder, seqs = two_files
    ds = SequenceDataset(folder)
    assert len(ds) == 8 and ds.frame_counts == [5, 3]
    assert ds._handles == {}, "files are opened lazily"
    item = ds[6]
    assert int(item["sequence"]) == 1 and int(item["frame"]) == 1
    for name in ("points", "mask", "labels", "silhouettes", "pose", "keypoints"):
        assert torch.equal(item[name], getattr(seqs[1], name)[1])
    assert int(ds[-1]["frame"]) == 2
    clone = pickle.loads(pickle.dumps(ds))  # handles are not pickled
    assert torch.equal(clone[0]["points"], seqs[0].points[0])
    ds.close()
    clone.close()


def test_dataset_with_dataloader_workers(two_files):
    folder, seqs = two_files
    ds = SequenceDataset([folder / "a.h5", folder / "b.h5"])
    loader = torch.utils.data.DataLoader(ds, batch_size=3, num_workers=2, collate_fn=collate_padded)
    seen = []
    for batch in loader:
        assert batch["points"].shape[1:] == (45, 3) or batch["points"].shape[1] == 30
        for i in range(batch["points"].shape[0]):
            s, t = int(batch["sequence"][i]), int(batch["frame"][i])
            seq = seqs[s]
            n = seq.points.shape[1]
            assert torch.equal(batch["points"][i, :n], seq.points[t])
            assert torch.equal(batch["mask"][i, :n], seq.mask[t]) and not batch["mask"][i, n:].any()
            assert torch.equal(batch["labels"][i, :n], seq.labels[t]) and (batch["labels"][i, n:] == -1).all()
            assert torch.equal(batch["pose"][i], seq.pose[t])
            assert torch.equal(batch["silhouettes"][i], seq.silhouettes[t])
            seen.append((s, t))
    assert seen == [(0, t) for t in range(5)] + [(1, t) for t in range(3)]


def test_collate_padded_rejects_mixed_items():
    a = {"points": torch.zeros(3, 3), "mask": torch.ones(3, dtype=torch.bool), "pose": torch.zeros(27)}
    b = {"points": torch.zeros(5, 3), "mask": torch.ones(5, dtype=torch.bool)}
    with pytest.raises(ShapeError, match="keys"):
        collate_padded([a, b])
    out = collate_padded([a, dict(b, pose=torch.ones(27))])
    assert out["points"].shape == (2, 5, 3) and out["mask"].sum() == 8
