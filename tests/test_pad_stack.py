"""Tests of torchhand.observe.voxels.pad_stack, the one padding helper of ragged voxel sets."""

from __future__ import annotations

import pytest
import torch

from torchhand.errors import ShapeError
from torchhand.observe.voxels import pad_stack


def naive_pad(xs, value, ragged):
    """Reference: fill a full tensor element by element."""
    sizes = [max(x.shape[d] for x in xs) for d in range(ragged)]
    out = torch.full((len(xs), *sizes, *xs[0].shape[ragged:]), value, dtype=xs[0].dtype)
    for i, x in enumerate(xs):
        for idx in torch.cartesian_prod(*[torch.arange(n) for n in x.shape[:ragged]]).reshape(-1, ragged):
            out[(i, *idx.tolist())] = x[tuple(idx.tolist())]
    return out


def test_frames_and_sequences_match_a_naive_fill():
    g = torch.Generator().manual_seed(0)
    frames = [torch.randn(n, 3, generator=g) for n in (4, 0, 7, 2)]
    out = pad_stack(frames, 0.0)
    assert out.shape == (4, 7, 3)
    assert torch.equal(out, naive_pad(frames, 0.0, 1))
    masks = [torch.ones(n, dtype=torch.bool) for n in (4, 0, 7, 2)]
    m = pad_stack(masks, False)
    assert m.dtype == torch.bool and m.sum(1).tolist() == [4, 0, 7, 2]
    seqs = [torch.randn(t, n, 3, generator=g, dtype=torch.float64) for t, n in ((3, 5), (1, 8), (2, 2))]
    out = pad_stack(seqs, -1.0, ragged=2)
    assert out.shape == (3, 3, 8, 3) and out.dtype == torch.float64
    assert torch.equal(out, naive_pad(seqs, -1.0, 2))


def test_min_size_and_a_single_tensor():
    x = torch.zeros(2, 0, 3)
    out = pad_stack([x], 0.0, ragged=2, min_size=(0, 1))
    assert out.shape == (1, 2, 1, 3)
    y = torch.arange(6.0).reshape(2, 3)
    assert torch.equal(pad_stack([y])[0], y)


def test_rejects_mismatched_inputs():
    with pytest.raises(ShapeError, match="at least one"):
        pad_stack([])
    with pytest.raises(ShapeError, match="only the first 1 dim"):
        pad_stack([torch.zeros(2, 3), torch.zeros(2, 2)])
    with pytest.raises(ShapeError, match="tensor 1"):
        pad_stack([torch.zeros(2, 3), torch.zeros(2)])
