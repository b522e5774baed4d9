"""Tests of torchhand.data.dataset: frames of many files, DataLoader workers, padded collation."""

from __future__ import annotations

import pickle

import pytest
import torch

from tests.sequence_helpers import write_valid
from torchhand.data.dataset import SequenceDataset, collate_padded
from torchhand.errors import ShapeError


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
