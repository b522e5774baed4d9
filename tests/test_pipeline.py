"""Tests of torchhand.pipeline: the one path from a sequence file to the tracker's inputs, and simulated files."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from tests.sequence_helpers import make_sequence, write_valid
from torchhand.data.sequence import read_sequence, write_sequence
from torchhand.hand import motions
from torchhand.observe.simulate import SimulationConfig
from torchhand.pipeline import (
    TrackInput,
    UnusableSequenceError,
    carve_sequence,
    load_for_tracking,
    simulate_sequence,
    stack_inputs,
    with_carved_voxels,
)

SIM = SimulationConfig(voxels="none", cameras=3, resolution=48, voxel_size=0.006)


@pytest.fixture(scope="module")
def silhouettes_only(model32, tmp_path_factory):
    """A file of 2 frames with silhouettes and ground truth, no voxels."""
    path = tmp_path_factory.mktemp("pipeline") / "sil.h5"
    write_sequence(path, simulate_sequence(model32, motions.wave(model32, 50)[:2], SIM))
    return path


def test_simulate_sequence_makes_a_valid_file(model32, tmp_path):
    poses = motions.wave(model32, 50)[:2]
    seq = simulate_sequence(model32, poses, dataclasses.replace(SIM, voxels="cylinders"))
    assert seq.num_frames == 2 and seq.silhouettes.shape == (2, 3, 48, 48) and seq.silhouettes.dtype == torch.uint8
    assert seq.points.dtype == torch.float32 and seq.mask.any(1).all() and seq.labels.max() <= 15
    assert seq.meta == {"hand": model32.description.name, "side": "right", "voxels": "cylinders"}
    torch.testing.assert_close(seq.keypoints, model32.keypoints(poses).float())
    write_sequence(tmp_path / "s.h5", seq)
    back = read_sequence(tmp_path / "s.h5")
    assert torch.equal(back.points, seq.points) and back.param_names == list(model32.param_names)
    assert back.cameras.num_cameras == 3
    quiet = simulate_sequence(model32, poses, dataclasses.replace(SIM, voxels="cylinders"), render_silhouettes=False)
    assert quiet.silhouettes is None and torch.equal(quiet.points, seq.points)


def test_hull_file_carries_no_labels(model32):
    seq = simulate_sequence(model32, motions.wave(model32, 50)[:1], dataclasses.replace(SIM, voxels="hull"))
    assert seq.labels is None and seq.mask.sum() > 0 and seq.voxel_size == SIM.voxel_size


def test_load_file_with_points_as_is(tmp_path):
    seq = write_valid(tmp_path / "s.h5", T=3, N=10)
    item = load_for_tracking(tmp_path / "s.h5", "pose")
    assert isinstance(item, TrackInput) and not item.carved and item.num_frames == 3
    assert torch.equal(item.points, seq.points) and torch.equal(item.mask, seq.mask)
    assert item.path == str(tmp_path / "s.h5")


def test_load_carves_a_file_without_points(silhouettes_only):
    item = load_for_tracking(silhouettes_only, "keypoints", voxel_size=0.006, for_metrics=True)
    assert item.carved and item.points.dtype == torch.float32 and item.mask.sum(1).min() > 0
    points, mask = carve_sequence(read_sequence(silhouettes_only), 0.006)
    assert torch.equal(item.points, points) and torch.equal(item.mask, mask)
    carved = with_carved_voxels(item.sequence, 0.006)
    assert torch.equal(carved.points, points) and carved.labels is None and carved.voxel_size == 0.006


@pytest.mark.parametrize(
    ("change", "init", "for_metrics", "reason"),
    [
        (dict(pose=None, param_names=None), "pose", False, r"no /pose ground truth for init 'pose'"),
        (dict(keypoints=None), "keypoints", False, "no /keypoints ground truth for init 'keypoints'"),
        (dict(keypoints=None), "pose", True, "no /keypoints ground truth for the metrics"),
    ],
)
def test_load_names_what_is_missing(tmp_path, change, init, for_metrics, reason):
    write_sequence(tmp_path / "s.h5", dataclasses.replace(make_sequence(), **change))
    with pytest.raises(UnusableSequenceError, match=reason) as info:
        load_for_tracking(tmp_path / "s.h5", init, for_metrics=for_metrics)
    assert info.value.path == str(tmp_path / "s.h5") and str(info.value).startswith(f"{tmp_path / 's.h5'}: ")


def test_load_without_anything_to_carve(tmp_path):
    seq = make_sequence(points=False)
    write_sequence(tmp_path / "blank.h5", dataclasses.replace(seq, silhouettes=torch.zeros_like(seq.silhouettes)))
    with pytest.raises(UnusableSequenceError, match="carving failed: ObservationError"):
        load_for_tracking(tmp_path / "blank.h5", "pose")
    no_cams = make_sequence(C=0, points=False)
    write_sequence(tmp_path / "nocam.h5", no_cams)
    with pytest.raises(UnusableSequenceError, match="no /points and no silhouettes to carve"):
        load_for_tracking(tmp_path / "nocam.h5", "pose")


def test_stack_inputs_pads_and_starts_from_frame_0(tmp_path):
    a = write_valid(tmp_path / "a.h5", T=3, N=10, seed=1)
    b = write_valid(tmp_path / "b.h5", T=5, N=4, seed=2)
    items = [load_for_tracking(tmp_path / n, "pose") for n in ("a.h5", "b.h5")]
    points, mask, start = stack_inputs(items, "pose", "cpu", torch.float64)
    assert points.shape == (2, 5, 10, 3) and points.dtype == torch.float64 and mask.shape == (2, 5, 10)
    assert torch.equal(points[0, :3], a.points.double()) and torch.equal(points[1, :, :4], b.points.double())
    assert not mask[0, 3:].any() and not mask[1, :, 4:].any() and (points[0, 3:] == 0).all()
    assert set(start) == {"init_pose"} and torch.equal(start["init_pose"], torch.stack([a.pose[0], b.pose[0]]).double())
    _, _, start = stack_inputs(items[1:], "keypoints", "cpu", torch.float32)
    assert set(start) == {"init_keypoints"} and torch.equal(start["init_keypoints"], b.keypoints[:1])
