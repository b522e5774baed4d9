"""Tests of torchhand.data.labels (the label shard format) and torchhand.data.dataset.LabelDataset."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
import torch

from torchhand.data.dataset import LabelDataset, collate_padded
from torchhand.data.labels import LABEL_FORMAT, file_sha256, read_label_shard, write_label_shard
from torchhand.errors import FileFormatError, TorchhandError


def samples(S, N=20, G=8, C=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    mask = torch.rand(S, N, generator=g) < 0.7
    mask[0] = True
    return {
        "points": torch.randn(S, N, 3, generator=g) * mask[..., None],
        "mask": mask,
        "labels": torch.where(mask, torch.randint(0, 16, (S, N), generator=g), -1),
        "grid": torch.rand(S, G, G, G, generator=g) < 0.1,
        "grid_origin": torch.randn(S, 3, generator=g),
        "voxel_size": torch.full((S,), 0.003),
        "pose": torch.randn(S, 27, generator=g),
        "keypoints": torch.randn(S, 21, 3, generator=g),
        "side": torch.randint(0, 2, (S,), generator=g),
        "silhouettes": torch.rand(S, C, 12, 13, generator=g) < 0.3,  # W = 13: not a multiple of 8
        "in_image": torch.rand(S, C, 21, generator=g) < 0.9,
    }


def test_shard_round_trip_is_exact_and_packs_booleans(tmp_path):
    data = samples(5)
    write_label_shard(tmp_path / "s.h5", data, first_sample=10, attrs={"seed": 3, "preset": "voxels"})
    back = read_label_shard(tmp_path / "s.h5")
    assert torch.equal(back["index"], torch.arange(10, 15))
    for k, v in data.items():
        assert back[k].dtype == (torch.long if k in ("labels", "side") else v.dtype), k
        assert torch.equal(back[k], v.to(back[k].dtype)), k
    with h5py.File(tmp_path / "s.h5") as f:
        assert f.attrs["format"] == LABEL_FORMAT and f["grid"].dtype == np.uint8 and f["grid"].shape == (5, 8, 8, 1)
        assert f["silhouettes"].attrs["bits"] == 13 and f["silhouettes"].shape[-1] == 2
        assert f.attrs["preset"] == "voxels"
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]
    assert len(file_sha256(tmp_path / "s.h5")) == 64


@pytest.mark.parametrize(
    "bad, match",
    [
        ({"nonsense": torch.zeros(2)}, "unknown labels"),
        ({"points": torch.zeros(2, 4, 3)}, "needs mask"),
        ({"pose": torch.zeros(2, 26)}, "pose: expected shape"),
        ({"pose": torch.zeros(2, 27), "keypoints": torch.zeros(3, 21, 3)}, r"S = 2 elsewhere"),
        ({"pose": torch.full((2, 27), float("nan"))}, "finite"),
        (
            {
                "points": torch.zeros(1, 2, 3),
                "mask": torch.ones(1, 2, dtype=torch.bool),
                "labels": torch.tensor([[0, 16]]),
            },
            r"\[-1, 15\]",
        ),  # fmt: skip
        ({"side": torch.tensor([2])}, "0 \\(right\\) or 1"),
        ({"grid": torch.zeros(1, 4, 4, 4)}, "bool"),
    ],
)
def test_bad_shards_are_refused_and_nothing_is_written(tmp_path, bad, match):
    with pytest.raises(FileFormatError, match=match):
        write_label_shard(tmp_path / "s.h5", bad)
    assert list(tmp_path.iterdir()) == []


def test_damaged_shards_name_the_file(tmp_path):
    write_label_shard(tmp_path / "s.h5", samples(2))
    with h5py.File(tmp_path / "s.h5", "a") as f:
        f.attrs["format"] = "torchhand.sequence"
    with pytest.raises(FileFormatError, match=r"s\.h5: root attribute 'format'"):
        read_label_shard(tmp_path / "s.h5")
    write_label_shard(tmp_path / "t.h5", samples(2))
    with h5py.File(tmp_path / "t.h5", "a") as f:
        del f["mask"]
    with pytest.raises(FileFormatError, match=r"t\.h5: /points needs /mask"):
        read_label_shard(tmp_path / "t.h5")
    (tmp_path / "u.h5").write_bytes(b"not hdf5")
    with pytest.raises(FileFormatError, match=r"u\.h5"):
        read_label_shard(tmp_path / "u.h5")


@pytest.fixture
def shards(tmp_path):
    a, b = samples(4, seed=1), samples(3, seed=2)
    write_label_shard(tmp_path / "shard_00001.h5", b, first_sample=4)  # names sort after: order is by first_sample
    write_label_shard(tmp_path / "shard_00000.h5", a, first_sample=0)
    return tmp_path, {k: torch.cat([a[k], b[k]]) for k in a}


def test_label_dataset_reads_samples_in_global_order(shards):
    root, data = shards
    ds = LabelDataset(root, keys=("pose", "grid"))
    assert len(ds) == 7
    for i in range(7):
        item = ds[i]
        assert set(item) == {"pose", "grid", "index"} and int(item["index"]) == i
        assert torch.equal(item["pose"], data["pose"][i]) and torch.equal(item["grid"], data["grid"][i])
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=7)))  # the default collate
    assert batch["grid"].shape == (7, 8, 8, 8)
    with pytest.raises(TorchhandError, match="keys"):
        LabelDataset(root, keys=("nope",))


def test_label_dataset_num_points_and_workers(shards):
    root, data = shards
    ds = LabelDataset(root, keys=("points", "labels"), num_points=12, seed=5)
    item = ds[5]
    assert item["points"].shape == (12, 3) and item["mask"].all()
    valid = data["points"][5][data["mask"][5]]
    assert (item["points"][:, None] == valid[None]).all(-1).any(1).all()
    for ctx in ("fork", "spawn"):
        loader = torch.utils.data.DataLoader(ds, batch_size=7, num_workers=2, multiprocessing_context=ctx)
        batch = next(iter(loader))
        assert torch.equal(batch["points"][5], item["points"]), ctx
    padded = collate_padded([LabelDataset(root, keys=("points",))[i] for i in range(3)])
    assert padded["points"].shape == (3, 20, 3)


def test_label_dataset_follows_the_manifest_and_refuses_overlaps(shards, tmp_path_factory):
    root, _ = shards
    (root / "manifest.json").write_text(json.dumps({"shards": [{"file": "shard_00000.h5"}]}))
    assert len(LabelDataset(root)) == 4
    other = tmp_path_factory.mktemp("overlap")
    write_label_shard(other / "a.h5", samples(3), first_sample=0)
    write_label_shard(other / "b.h5", samples(3), first_sample=2)
    with pytest.raises(FileFormatError, match="overlap"):
        LabelDataset(other)
    with pytest.raises(FileFormatError, match="no label shards"):
        LabelDataset(tmp_path_factory.mktemp("empty"))


def test_lattice_points_are_stored_as_index_differences_and_read_back_exactly(tmp_path):
    from torchhand import HandModel
    from torchhand.observe.samples import voxel_samples

    model = HandModel()
    poses = model.random_pose(3, generator=torch.Generator().manual_seed(1), margin=0.1)
    s = voxel_samples(model, poses, 0.004, 32)
    s.pop("grid_outside")
    write_label_shard(tmp_path / "lattice.h5", s)
    with h5py.File(tmp_path / "lattice.h5") as f:
        assert f["points"].dtype == np.int16 and f["points"].attrs["lattice"] == pytest.approx(0.004)
    back = read_label_shard(tmp_path / "lattice.h5")
    assert torch.equal(back["points"], s["points"])  # bit for bit
    one = LabelDataset(tmp_path / "lattice.h5", keys=("points",))[2]  # random access reads one sample
    assert torch.equal(one["points"], s["points"][2])
    s["points"] = s["points"] + 1e-4 * s["mask"][..., None]  # off the lattice: stored as float32
    write_label_shard(tmp_path / "float.h5", s)
    with h5py.File(tmp_path / "float.h5") as f:
        assert f["points"].dtype == np.float32
    assert torch.equal(read_label_shard(tmp_path / "float.h5")["points"], s["points"])
