"""Tests of torchhand.data.pipeline: the one path from a sequence file to the tracker's inputs, and simulated files."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from tests.sequence_helpers import make_sequence, write_valid
from torchhand.data.pipeline import (
    HandSpec,
    TrackInput,
    UnusableSequenceError,
    carve_sequence,
    load_for_tracking,
    simulate_sequence,
    stack_inputs,
    with_carved_voxels,
)
from torchhand.data.sequence import read_sequence, write_sequence
from torchhand.errors import TorchhandError
from torchhand.hand import motions
from torchhand.observe.simulate import SimulationConfig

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
    assert seq.meta == {**HandSpec().attrs(), "voxels": "cylinders"}  # the default hand's shape, as JSON
    assert seq.meta["hand"] == model32.description.name and seq.meta["side"] == "right"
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


# ------------------------------------------------------------------------------ issue 9: the hand of a file
def test_item5_hand_for_file_rules():
    """The file's hand by default; a contradicting hand or side is an error unless overridden; a file without a
    stored hand gets the asked-for or default hand (on the side it records) with a notice."""
    from torchhand.data.pipeline import HandMismatchError, hand_for_file
    from torchhand.hand.shape import HandShape

    small = HandSpec(HandShape().scaled(0.85))
    attrs = small.attrs()
    assert attrs["hand"] == "torchhand_right_default_x0.85" and attrs["side"] == "right"
    spec, notice = hand_for_file(attrs, "f.h5")
    assert spec.same_hand(small) and spec.shape == small.shape and notice is None
    renamed = HandSpec(dataclasses.replace(small.shape, name="mine"))
    assert hand_for_file(attrs, "f.h5", hand=renamed)[0].same_hand(small)  # names do not matter, values do
    with pytest.raises(HandMismatchError, match=r"f.h5: the file's hand is .* the side asked for is left"):
        hand_for_file(attrs, "f.h5", side="left")
    with pytest.raises(HandMismatchError, match="of other dimensions"):
        hand_for_file(attrs, "f.h5", hand=HandSpec())
    spec, _ = hand_for_file(attrs, "f.h5", hand=HandSpec(), side="left", override=True)
    assert spec.same_hand(HandSpec(side="left"))
    spec, _ = hand_for_file(attrs, "f.h5", side="left", override=True)
    assert spec.shape == small.shape and spec.side == "left"
    # a URDF hand is recorded as its text and compared by it
    urdf = HandSpec.from_urdf(small.urdf)
    assert urdf.shape is None and urdf.same_hand(small) and "hand_urdf" in urdf.attrs()
    assert hand_for_file(urdf.attrs(), "f.h5")[0].same_hand(small)
    # files that record no hand
    spec, notice = hand_for_file({"hand": "right"}, "old.h5")
    assert spec.same_hand(HandSpec()) and notice == "old.h5 records no hand: tracking it with the default right hand"
    spec, notice = hand_for_file({"side": "left"}, "old.h5")
    assert spec.side == "left" and "default left hand" in notice
    with pytest.raises(HandMismatchError, match="records a left hand"):
        hand_for_file({"side": "left"}, "old.h5", side="right")
    assert hand_for_file({}, "old.h5", hand=small) == (small, None)


def test_item5_a_damaged_stored_hand_names_the_file():
    from torchhand.errors import FileFormatError

    with pytest.raises(FileFormatError, match=r"f.h5: root attribute 'hand_shape' is not a usable hand"):
        HandSpec.from_attrs({"hand_shape": '{"format": "torchhand.shape"}'}, "f.h5")
    with pytest.raises(FileFormatError, match="'hand_urdf'"):
        HandSpec.from_attrs({"hand_urdf": "<robot>"}, "f.h5")


def test_item5_simulated_files_record_their_hand(model32):
    from torchhand.hand.shape import HandShape

    shape = HandShape().scaled(0.9)
    spec = HandSpec(shape, "left")
    seq = simulate_sequence(spec.model(), motions.static(model32, "open", 1), SIM, hand=spec)
    assert seq.meta["hand_shape"] == spec.attrs()["hand_shape"] and seq.meta["side"] == "left"
    with pytest.raises(TorchhandError, match="is not the model's hand"):
        simulate_sequence(model32, motions.static(model32, "open", 1), SIM, hand=spec)


def test_item5_param_names_are_checked_against_the_models(tmp_path):
    from torchhand.errors import FileFormatError

    seq = make_sequence()
    seq.param_names = list(reversed(seq.param_names))
    write_sequence(tmp_path / "s.h5", seq)
    with pytest.raises(FileFormatError, match=r"s.h5: root attribute 'param_names' is not the hand model's.*column 0"):
        load_for_tracking(tmp_path / "s.h5", "pose")


def test_item1_carving_updates_the_metadata_and_keeps_matching_labels(silhouettes_only):
    seq = read_sequence(silhouettes_only)
    carved = with_carved_voxels(seq, 0.006)
    assert carved.meta["voxels"] == "hull" and carved.voxel_size == 0.006
    labelled = dataclasses.replace(carved, labels=torch.zeros(carved.mask.shape, dtype=torch.long))
    again = with_carved_voxels(labelled, 0.006)  # the same voxels again: the labels still label them
    assert again.labels is not None and torch.equal(again.labels, labelled.labels)
    assert with_carved_voxels(labelled, 0.005).labels is None


# ------------------------------------------------------------------------------ issue 9: simulation nonsense
@pytest.mark.parametrize(
    ("change", "match"),
    [
        (dict(jitter=-0.001), "jitter: expected >= 0"),
        (dict(outliers=-0.1), r"outliers: expected a number in \[0, 1\]"),
        (dict(outliers=2.0), r"outliers: expected a number in \[0, 1\]"),
        (dict(drop=1.5), "drop"),
        (dict(flip=-0.5), "flip"),
        (dict(missing_camera=-1), "missing_camera: expected an integer >= 0"),
        (dict(min_cameras=0), "min_cameras"),
        (dict(voxel_size=1.0), r"voxel_size: expected a voxel edge in \(0, 0.02\]"),
        (dict(voxel_size=0.0), "voxel_size"),
        (dict(erode=-1), "erode"),
        (dict(cameras=0), "cameras"),
        (dict(distance=0.0), "distance"),
    ],
)
def test_nonsense_simulation_settings_are_rejected(change, match):
    with pytest.raises(TorchhandError, match=match):
        SimulationConfig(**change)


def test_nonsense_missing_camera_and_min_cameras_beyond_the_rig(model32):
    poses = motions.static(model32, "open", 1)
    with pytest.raises(TorchhandError, match=r"missing_camera: expected a camera index in \[0, 3\)"):
        simulate_sequence(model32, poses, dataclasses.replace(SIM, missing_camera=3))
    with pytest.raises(TorchhandError, match="at most the rig's 3 cameras"):
        simulate_sequence(model32, poses, dataclasses.replace(SIM, min_cameras=4))


def test_nonsense_frames_outside_cameras_are_counted(model32):
    """A hand that moves out of some cameras' view: the frames are counted in a TorchhandWarning, both the ones
    cut at an image's border and the ones seen by fewer cameras than the hull needs."""
    from torchhand.errors import TorchhandWarning
    from torchhand.observe.cameras import default_rig
    from torchhand.observe.simulate import image_coverage

    poses = motions.static(model32, "open", 3)
    poses[2, 0] += 0.35  # frame 2 far to the side
    rig = default_rig(4, resolution=48)
    config = dataclasses.replace(SIM, min_cameras=4)
    with pytest.warns(TorchhandWarning) as record:
        seq = simulate_sequence(model32, poses, config, cameras=rig)
    messages = [str(w.message) for w in record]
    seen, cut = image_coverage(seq.silhouettes)
    assert not seen[2].all() and seen[:2].all()
    assert any(m.startswith("1 of 3 frames are seen by fewer than 4 of the 4 cameras") for m in messages), messages
    assert any("of 3 frames: the hand is not wholly inside the image of camera(s)" in m for m in messages), messages


def test_image_coverage_known_answer():
    from torchhand.observe.simulate import image_coverage

    sil = torch.zeros(2, 3, 5, 5, dtype=torch.bool)
    sil[0, 0, 2, 2] = True  # inside
    sil[0, 1, 0, 3] = True  # at the top border
    sil[1, 2, 4, 4] = True  # in a corner
    seen, cut = image_coverage(sil)
    assert seen.tolist() == [[True, True, False], [False, False, True]]
    assert cut.tolist() == [[False, True, False], [False, False, True]]
