"""Tests of torchhand.data.result: round trip of a TrackResult of one sequence, validation of data and files."""

from __future__ import annotations

import h5py
import numpy as np
import pytest
import torch

from tests.sequence_helpers import listing, one_sequence, write_valid
from torchhand.data.result import QUALITY_NOT_RECORDED, read_result, write_result
from torchhand.errors import FileFormatError


def test_result_round_trip(tmp_path):
    g = torch.Generator().manual_seed(0)
    T = 5
    loglik = torch.randn(1, T, generator=g)
    loglik[0, 3] = -torch.inf  # a failed frame
    res = one_sequence(
        T,
        pose=torch.randn(1, T, 27, generator=g),
        keypoints=torch.randn(1, T, 21, 3, generator=g),
        loglik=loglik,
        iterations=torch.tensor([[3, 7, 12, 50, 4]]),  # int64 in, int32 on file
        converged=torch.tensor([[True, True, False, False, True]]),
    )
    attrs = {"method": "ecm", "hand": "right", "sequence": "seq.h5", "tol": 1e-4, "max_iter": 50}
    write_result(tmp_path / "r.h5", res, attrs)
    back = read_result(tmp_path / "r.h5")
    for name in ("pose", "keypoints", "loglik", "converged"):
        x = getattr(res, name)[0]
        assert back[name].dtype == x.dtype and torch.equal(back[name], x), name
    assert back["iterations"].dtype == torch.int32 and torch.equal(back["iterations"].long(), res.iterations[0])
    assert back["attrs"] == attrs
    with h5py.File(tmp_path / "r.h5") as f:
        assert f.attrs["format"] == "torchhand.result" and f["pose"].chunks == (1, 27)
        assert set(f) == {"pose", "keypoints", "loglik", "iterations", "converged", "empty", "sparse", "reinitialized",
                          "health", "quality", "lost"}  # fmt: skip


def test_result_of_a_real_track_call(tmp_path, model32):
    from torchhand.estimate import track
    from torchhand.observe.simulate import SimulationConfig, simulate_voxels

    truth = model32.rest_pose(2)
    points, mask, _ = simulate_voxels(model32, truth, SimulationConfig(voxel_size=0.006))
    res = track(model32, points[None].repeat(2, 1, 1, 1), mask[None].repeat(2, 1, 1), init_pose=truth[:1].repeat(2, 1))
    write_result(tmp_path / "r.h5", res.sequence(1), {"method": "exact", "hand": "default"})
    back = read_result(tmp_path / "r.h5")
    assert torch.equal(back["pose"], res.pose[1].float()) and torch.equal(back["converged"], res.converged[1])
    assert torch.equal(back["quality"], res.quality[1].float()) and torch.equal(back["lost"], res.lost[1])
    assert (back["quality"] > 0.4).all() and not back["lost"].any()
    with pytest.raises(FileFormatError, match="S = 1"):
        write_result(tmp_path / "two.h5", res, {"method": "exact", "hand": "default"})
    assert listing(tmp_path) == ["r.h5"]


@pytest.mark.parametrize(
    ("override", "match"),
    [
        ({"loglik": torch.tensor([[0.0, float("nan"), 0.0]])}, "loglik.*NaN"),
        ({"iterations": torch.zeros(1, 3)}, "iterations.*integer"),
        ({"iterations": torch.tensor([[1, -1, 2]])}, "iterations.*non-negative"),
        ({"converged": torch.ones(1, 4, dtype=torch.bool)}, "converged.*T = 3"),
        ({"pose": torch.zeros(1, 3, 26)}, r"pose: expected shape \(T 27\)"),
        ({"pose": torch.zeros(3, 27)}, "one sequence"),
        ({"keypoints": None}, "keypoints: expected a tensor"),
    ],
)
def test_write_result_rejects_bad_data(tmp_path, override, match):
    with pytest.raises(FileFormatError, match=match):
        write_result(tmp_path / "r.h5", one_sequence(3, **override), {"method": "ecm", "hand": "h"})
    assert listing(tmp_path) == []


def test_write_result_rejects_bad_attrs(tmp_path):
    for attrs, match in (
        ({"method": "ecm"}, "hand"),
        ([("method", "m")], "dict"),
        ({"method": "m", "hand": "h", "format": "x"}, "reserved"),
    ):
        with pytest.raises(FileFormatError, match=match):
            write_result(tmp_path / "r.h5", one_sequence(), attrs)
    assert listing(tmp_path) == []


def test_read_result_rejects_other_files(tmp_path):
    write_valid(tmp_path / "s.h5")
    with pytest.raises(FileFormatError, match="'format' is 'torchhand.sequence'"):
        read_result(tmp_path / "s.h5")
    write_result(tmp_path / "r.h5", one_sequence(2), {"method": "m", "hand": "h"})
    with h5py.File(tmp_path / "r.h5", "a") as f:
        del f["iterations"]
        f.create_dataset("iterations", data=np.zeros(2, np.int64))
    with pytest.raises(FileFormatError, match="/iterations: expected dtype int32"):
        read_result(tmp_path / "r.h5")
    with pytest.raises(FileNotFoundError):
        read_result(tmp_path / "missing.h5")


def test_item3_result_files_store_empty_and_sparse_frames(tmp_path):
    empty = torch.tensor([[False, True, True, False]])
    sparse = torch.tensor([[True, False, False, False]])
    write_result(tmp_path / "r.h5", one_sequence(4, empty=empty, sparse=sparse), {"method": "m", "hand": "h"})
    back = read_result(tmp_path / "r.h5")
    assert back["empty"].dtype == torch.bool and torch.equal(back["empty"], empty[0])
    assert torch.equal(back["sparse"], sparse[0])
    with h5py.File(tmp_path / "r.h5") as f:
        assert f["empty"].dtype == np.bool_ and f["sparse"].shape == (4,)
    with pytest.raises(FileFormatError, match="empty.*T = 4"):
        write_result(
            tmp_path / "bad.h5", one_sequence(4, empty=torch.ones(1, 3, dtype=torch.bool)), {"method": "m", "hand": "h"}
        )
    with pytest.raises(FileFormatError, match="sparse.*bool"):
        write_result(tmp_path / "bad.h5", one_sequence(4, sparse=torch.ones(1, 4)), {"method": "m", "hand": "h"})
    assert listing(tmp_path) == ["r.h5"]


def test_item3_old_result_files_without_flags_read_as_all_false(tmp_path):
    write_result(tmp_path / "r.h5", one_sequence(3), {"method": "m", "hand": "h"})  # no flags given: all False
    with h5py.File(tmp_path / "r.h5", "a") as f:
        assert not f["empty"][()].any()
        del f["empty"], f["sparse"]  # as written before the flags existed
    back = read_result(tmp_path / "r.h5")
    assert torch.equal(back["empty"], torch.zeros(3, dtype=torch.bool)) and not back["sparse"].any()
    with h5py.File(tmp_path / "r.h5", "a") as f:
        f.create_dataset("empty", data=np.zeros(3, np.int8))
    with pytest.raises(FileFormatError, match="/empty: expected dtype bool"):
        read_result(tmp_path / "r.h5")


def test_result_files_store_health_and_reinitialized(tmp_path):
    health = torch.tensor([[1.0, 0.5, -2.25, 0.75]], dtype=torch.float64)
    reinit = torch.tensor([[False, False, True, False]])
    res = one_sequence(4, health=health, reinitialized=reinit)
    write_result(tmp_path / "r.h5", res, {"method": "m", "hand": "h"})
    back = read_result(tmp_path / "r.h5")
    assert back["health"].dtype == torch.float32 and torch.equal(back["health"], health[0].float())
    assert back["reinitialized"].dtype == torch.bool and torch.equal(back["reinitialized"], reinit[0])
    with pytest.raises(FileFormatError, match="health.*finite"):
        write_result(
            tmp_path / "bad.h5", one_sequence(4, health=torch.full((1, 4), float("nan"))), {"method": "m", "hand": "h"}
        )
    with pytest.raises(FileFormatError, match="health.*T = 4"):
        write_result(tmp_path / "bad.h5", one_sequence(4, health=torch.ones(1, 3)), {"method": "m", "hand": "h"})
    with pytest.raises(FileFormatError, match="reinitialized.*bool"):
        write_result(tmp_path / "bad.h5", one_sequence(4, reinitialized=torch.ones(1, 4)), {"method": "m", "hand": "h"})
    # a file written before health and reinitialized existed: health all 1, nothing re-initialised
    with h5py.File(tmp_path / "r.h5", "a") as f:
        del f["health"], f["reinitialized"]
    back = read_result(tmp_path / "r.h5")
    assert torch.equal(back["health"], torch.ones(4)) and not back["reinitialized"].any()
    assert listing(tmp_path) == ["r.h5"]


def test_result_files_store_quality_and_lost(tmp_path):
    quality = torch.tensor([[0.8, 0.05, 0.0, 1.0]], dtype=torch.float64)
    lost = torch.tensor([[False, True, False, False]])
    write_result(tmp_path / "r.h5", one_sequence(4, quality=quality, lost=lost), {"method": "m", "hand": "h"})
    back = read_result(tmp_path / "r.h5")
    assert back["quality"].dtype == torch.float32 and torch.equal(back["quality"], quality[0].float())
    assert back["lost"].dtype == torch.bool and torch.equal(back["lost"], lost[0])
    with h5py.File(tmp_path / "r.h5") as f:
        assert f["quality"].dtype == np.float32 and f["lost"].dtype == np.bool_ and f["quality"].chunks == (1,)
    for bad, match in (
        (torch.tensor([[0.5, float("nan"), 0.5, 0.5]]), "quality.*finite"),
        (torch.tensor([[0.5, 1.5, -0.5, 0.5]]), r"quality: expected values in \[0, 1\].*\[1.5, -0.5\]"),
        (torch.ones(1, 3), "quality.*T = 4"),
        (torch.ones(1, 4, dtype=torch.bool), "quality.*floating"),
    ):
        with pytest.raises(FileFormatError, match=match):
            write_result(tmp_path / "bad.h5", one_sequence(4, quality=bad), {"method": "m", "hand": "h"})
    with pytest.raises(FileFormatError, match="lost.*bool"):
        write_result(tmp_path / "bad.h5", one_sequence(4, lost=torch.ones(1, 4)), {"method": "m", "hand": "h"})
    # a result without them: quality not recorded, nothing lost
    write_result(tmp_path / "none.h5", one_sequence(4), {"method": "m", "hand": "h"})
    back = read_result(tmp_path / "none.h5")
    assert torch.equal(back["quality"], torch.full((4,), QUALITY_NOT_RECORDED)) and not back["lost"].any()
    # a file written before they existed reads the same
    with h5py.File(tmp_path / "r.h5", "a") as f:
        del f["quality"], f["lost"]
    back = read_result(tmp_path / "r.h5")
    assert torch.equal(back["quality"], torch.full((4,), -1.0)) and not back["lost"].any()
    # a damaged one is refused on reading
    with h5py.File(tmp_path / "r.h5", "a") as f:
        f.create_dataset("quality", data=np.full(4, 2.0, np.float32))
    with pytest.raises(FileFormatError, match=r"/quality: expected values in \[0, 1\]"):
        read_result(tmp_path / "r.h5")
    assert listing(tmp_path) == ["none.h5", "r.h5"]
