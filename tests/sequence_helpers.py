"""Small valid sequences for the tests of torchhand.data and torchhand.data.pipeline."""

from __future__ import annotations

import os
from types import SimpleNamespace

import torch

from torchhand.data.sequence import SequenceData, write_sequence
from torchhand.layout import PARAM_NAMES as LAYOUT_PARAM_NAMES

PARAM_NAMES = list(LAYOUT_PARAM_NAMES)  # the model's pose layout: track and eval check a file's names against it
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


def make_sequence(T=4, N=30, C=2, H=6, W=8, seed=0, silhouettes=True, points=True) -> SequenceData:
    """Random content of every dataset (not a real hand): cameras translated but not rotated."""
    g = torch.Generator().manual_seed(seed)
    K = torch.tensor([[500.0, 0, W / 2], [0, 500.0, H / 2], [0, 0, 1]]).expand(C, 3, 3).clone()
    Tcw = torch.eye(4).expand(C, 4, 4).clone()
    Tcw[:, :3, 3] = torch.randn(C, 3, generator=g)
    seq = SequenceData(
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


def assert_same(a: SequenceData, b: SequenceData) -> None:
    for name in FIELDS:
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None), name
        if x is not None:
            assert x.dtype == y.dtype and torch.equal(x, y), name
    assert a.voxel_size == b.voxel_size and a.param_names == b.param_names and a.meta == b.meta


def listing(folder) -> list[str]:
    return sorted(os.listdir(folder))


def write_valid(path, **kw) -> SequenceData:
    seq = make_sequence(**kw)
    write_sequence(path, seq)
    return seq


def one_sequence(T: int = 3, **override) -> SimpleNamespace:
    """The fields of a TrackResult of one sequence (S = 1) that a result file stores."""
    fields = dict(
        pose=torch.zeros(1, T, 27),
        keypoints=torch.zeros(1, T, 21, 3),
        loglik=torch.zeros(1, T),
        iterations=torch.zeros(1, T, dtype=torch.int32),
        converged=torch.ones(1, T, dtype=torch.bool),
    )
    fields.update(override)
    return SimpleNamespace(**fields)
