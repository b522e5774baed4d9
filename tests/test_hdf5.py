"""Tests of torchhand.data.hdf5: the shared checks and the atomic writes of sequence and result files."""

from __future__ import annotations

import os

import h5py
import numpy as np
import pytest
import torch

from tests.sequence_helpers import assert_same, listing, make_sequence, one_sequence, write_valid
from torchhand.data import hdf5
from torchhand.data.result import write_result
from torchhand.data.sequence import read_sequence, write_sequence
from torchhand.errors import FileFormatError

# ----------------------------------------------------------------------------------------- checks


def test_check_array_binds_sizes_and_names_the_file():
    sizes: dict[str, int] = {}
    out = hdf5.check_array("f.h5", "pose", torch.zeros(4, 27), ("T", 27), "float", sizes)
    assert isinstance(out, np.ndarray) and sizes == {"T": 4}
    with pytest.raises(
        FileFormatError, match=r"^f\.h5: keypoints: expected shape \(T 21 3\), got \(5, 21, 3\) \(T = 4"
    ):
        hdf5.check_array("f.h5", "keypoints", np.zeros((5, 21, 3)), ("T", 21, 3), "float", sizes)
    with pytest.raises(FileFormatError, match="f.h5: mask: expected bool values, got dtype int64"):
        hdf5.check_array("f.h5", "mask", np.zeros(4, np.int64), ("T",), "bool", sizes)
    with pytest.raises(FileFormatError, match="1 NaN and 1 inf"):
        hdf5.check_array("f.h5", "x", np.array([np.nan, np.inf, 0.0]), ("N",), "float", {})
    assert hdf5.check_array("f.h5", "labels", np.array([True]), ("N",), "intbool", {}).dtype == bool


def test_attributes_and_header(tmp_path):
    assert hdf5.attr_value(b"abc") == "abc" and hdf5.attr_value(np.int64(3)) == 3
    assert hdf5.attr_value(np.array([b"a", b"b"], dtype="S1")) == ["a", "b"]
    assert hdf5.check_attrs("f", {"n": np.float32(0.5)}, ()) == {"n": 0.5}
    with pytest.raises(FileFormatError, match="reserved"):
        hdf5.check_attrs("f", {"format": "x"}, ("format",))
    with h5py.File(tmp_path / "x.h5", "w") as f:
        f.attrs["format"] = "a.format"
        f.attrs["version"] = hdf5.FORMAT_VERSION
        hdf5.check_header("x", f, "a.format")
        with pytest.raises(FileFormatError, match="'format' is 'a.format', expected 'b'"):
            hdf5.check_header("x", f, "b")
        f.attrs["version"] = True
        with pytest.raises(FileFormatError, match="unsupported version True"):
            hdf5.check_header("x", f, "a.format")
        f.create_group("g")
        with pytest.raises(FileFormatError, match="/g is a Group"):
            hdf5.get_dataset("x", f, "g", required=True)
        assert hdf5.get_dataset("x", f, "missing", required=False) is None


def test_open_file_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        with hdf5.open_file(tmp_path / "missing.h5"):
            pass
    (tmp_path / "text.h5").write_text("not hdf5")
    with pytest.raises(FileFormatError, match="cannot be read as an HDF5 file"):
        with hdf5.open_file(tmp_path / "text.h5"):
            pass


# -------------------------------------------------------------------------------------- atomicity


def failing_after(n: int, monkeypatch) -> dict:
    """Make the (n+1)-th dataset creation fail, like a full disk."""
    real = h5py.Group.create_dataset
    calls = {"n": 0}

    def create(self, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] > n:
            raise RuntimeError("disk full (simulated)")
        return real(self, *args, **kwargs)

    monkeypatch.setattr(h5py.Group, "create_dataset", create)
    return calls


def test_interrupted_write_leaves_nothing(tmp_path, monkeypatch):
    calls = failing_after(4, monkeypatch)  # cameras and silhouettes written, then a failure
    with pytest.raises(RuntimeError, match="simulated"):
        write_sequence(tmp_path / "s.h5", make_sequence())
    assert calls["n"] == 5
    assert listing(tmp_path) == []


def test_interrupt_by_ctrl_c_leaves_nothing(tmp_path, monkeypatch):
    def create(self, *args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(h5py.Group, "create_dataset", create)
    with pytest.raises(KeyboardInterrupt):
        write_result(tmp_path / "r.h5", one_sequence(), {"method": "m", "hand": "h"})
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
        write_result(path, one_sequence(2), {"method": "m", "hand": "h"})
    assert listing(tmp_path) == ["s.h5"]
    assert path.read_bytes() == before
    assert_same(original, read_sequence(path))


def test_temporary_file_is_hidden_next_to_target(tmp_path, monkeypatch):
    seen = []
    real = h5py.Group.create_dataset

    def spy(self, *args, **kwargs):
        seen.append(self.file.filename)
        return real(self, *args, **kwargs)

    monkeypatch.setattr(h5py.Group, "create_dataset", spy)
    write_sequence(tmp_path / "s.h5", make_sequence())
    name = os.path.basename(seen[0])
    assert os.path.dirname(seen[0]) == str(tmp_path) and name.startswith(".s.h5.tmp-")
    assert listing(tmp_path) == ["s.h5"]
    umask = os.umask(0)
    os.umask(umask)
    assert (tmp_path / "s.h5").stat().st_mode & 0o777 == 0o666 & ~umask  # as open() would make it
