"""Tests of torchhand.data.dataset: frames of many files, DataLoader workers, padded collation."""

from __future__ import annotations

import pickle

import h5py
import pytest
import torch

from tests.sequence_helpers import write_valid
from torchhand.data.dataset import SequenceDataset, collate_padded
from torchhand.errors import FileFormatError, ShapeError, TorchhandError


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


def test_collate_padded_rejects_ragged_fixed_dims():
    a = {"points": torch.zeros(3, 3), "mask": torch.ones(3, dtype=torch.bool)}
    b = {"points": torch.zeros(5, 2), "mask": torch.ones(5, dtype=torch.bool)}
    with pytest.raises(ShapeError, match="'points' has different shapes"):
        collate_padded([a, b])
    with pytest.raises(ShapeError, match="non-empty"):
        collate_padded([])


def test_dataset_reads_only_the_keys_asked_for(two_files, monkeypatch):
    folder, seqs = two_files
    ds = SequenceDataset(folder, keys=("points", "pose"))
    assert ds.keys == ("points", "pose", "mask")  # the valid voxels come with the points
    item = ds[6]
    assert set(item) == {"points", "mask", "pose", "sequence", "frame"}
    assert torch.equal(item["pose"], seqs[1].pose[1]) and torch.equal(item["mask"], seqs[1].mask[1])
    opened = []
    real = h5py.Dataset.__getitem__

    def spy(self, key):
        opened.append(self.name)
        return real(self, key)

    only = SequenceDataset(folder, keys=["keypoints"])
    monkeypatch.setattr(h5py.Dataset, "__getitem__", spy)
    only[0]
    assert opened == ["/keypoints"]  # no silhouettes, voxels or labels were read
    with pytest.raises(TorchhandError, match="keys"):
        SequenceDataset(folder, keys=["nonsense"])


def test_dataset_missing_key_names_the_file(tmp_path):
    seq = write_valid(tmp_path / "a.h5", T=2, N=5, seed=1)
    assert seq.pose is not None
    import dataclasses

    from torchhand.data.sequence import write_sequence

    write_sequence(tmp_path / "b.h5", dataclasses.replace(seq, pose=None, param_names=None))
    with pytest.raises(FileFormatError, match=r"b\.h5: no /pose"):
        SequenceDataset(tmp_path, keys=["pose"])


def test_dataset_num_points_gives_fixed_size_reproducible_subsets(two_files):
    folder, seqs = two_files
    ds = SequenceDataset(folder, num_points=40, seed=7)
    a, b = ds[0], ds[6]
    assert a["points"].shape == b["points"].shape == (40, 3) and a["mask"].all() and b["mask"].all()
    for item, seq, t in ((a, seqs[0], 0), (b, seqs[1], 1)):
        valid = seq.points[t][seq.mask[t]]
        same = (item["points"][:, None] == valid[None]).all(-1)  # (40, n): draw i is valid voxel j
        assert same.any(1).all()  # every draw is a valid voxel of the frame ...
        assert torch.equal(item["labels"], seq.labels[t][seq.mask[t]][same.float().argmax(1)])  # ... with its label
        if valid.shape[0] >= 40:
            assert same.float().argmax(1).unique().numel() == 40  # without replacement when there are enough
    assert torch.equal(SequenceDataset(folder, num_points=40, seed=7)[6]["points"], b["points"])  # (seed, index)
    assert not torch.equal(SequenceDataset(folder, num_points=40, seed=8)[6]["points"], b["points"])
    ds.set_epoch(1)
    epoch1 = ds[0]["points"]
    assert not torch.equal(epoch1, a["points"])
    loader = torch.utils.data.DataLoader(ds, batch_size=4, num_workers=2)  # PyTorch's default collate
    batch = next(iter(loader))
    assert batch["points"].shape == (4, 40, 3)
    assert torch.equal(batch["points"][0], epoch1)  # the workers draw what the main process draws
    with pytest.raises(TorchhandError, match="num_points"):
        SequenceDataset(folder, num_points=0)


def test_dataset_num_points_with_few_or_no_voxels(tmp_path):
    import dataclasses

    from torchhand.data.sequence import write_sequence

    seq = write_valid(tmp_path / "a.h5", T=2, N=6, seed=2)
    mask = torch.zeros_like(seq.mask)
    mask[0, :3] = True  # frame 0: three voxels; frame 1: none
    write_sequence(tmp_path / "a.h5", dataclasses.replace(seq, mask=mask))
    ds = SequenceDataset(tmp_path / "a.h5", num_points=10)
    few, none = ds[0], ds[1]
    assert few["mask"].all() and (few["points"][:, None] == seq.points[0, :3][None]).all(-1).any(1).all()
    assert not none["mask"].any() and (none["points"] == 0).all() and (none["labels"] == -1).all()


def test_dataset_keys_and_num_points_under_spawn(two_files):
    folder, _ = two_files
    ds = SequenceDataset(folder, keys=("points", "keypoints"), num_points=16, seed=3)
    loader = torch.utils.data.DataLoader(ds, batch_size=8, num_workers=2, multiprocessing_context="spawn")
    batch = next(iter(loader))
    assert set(batch) == {"points", "mask", "keypoints", "sequence", "frame"}
    for i in range(8):
        assert torch.equal(batch["points"][i], ds[i]["points"])
