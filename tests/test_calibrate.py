"""Tests of torchhand.estimate.calibrate: hand-shape calibration from voxel frames."""

from __future__ import annotations

import math

import pytest
import torch

from torchhand.errors import ModelError, ShapeError
from torchhand.estimate.calibrate import (
    CalibrationConfig,
    CalibrationError,
    calibrate_shape,
    select_frames,
    shape_prior,
)
from torchhand.estimate.occupancy import cylinder_sdf, occupancy_cells, occupancy_cross_entropy
from torchhand.hand.model import HandModel
from torchhand.hand.motions import random_motion
from torchhand.hand.shape import HandShape
from torchhand.observe.simulate import SimulationConfig, simulate_voxels


def _scaled_hand(seed: int) -> HandShape:
    """The default hand with every segment length and radius scaled by its own factor in [0.85, 1.15]."""
    g = torch.Generator().manual_seed(seed)
    v = HandShape().to_vector()
    v[:30] = v[:30] * (0.85 + 0.3 * torch.rand(30, generator=g, dtype=torch.float64))
    return HandShape.from_vector(v, name="scaled")


@pytest.fixture(scope="module")
def scene():
    true = _scaled_hand(1)
    model = HandModel.from_shape(true)
    poses = random_motion(model, 40, seed=3)
    points, mask, _ = simulate_voxels(model, poses, SimulationConfig(voxel_size=0.003))
    return true, poses, points, mask


def test_select_frames_spreads_over_flexion():
    poses = torch.zeros(6, 27)
    poses[:, 10] = torch.tensor([0.0, 0.01, 0.02, 1.0, 1.01, 0.5])
    idx = select_frames(poses, 3)
    assert idx.tolist() == sorted(idx.tolist()) and len(idx) == 3
    picked = set(idx.tolist())
    assert picked & {0, 1, 2} and picked & {3, 4} and 5 in picked
    valid = torch.tensor([True, False, True, False, True, True])
    assert set(select_frames(poses, 10, valid).tolist()) == {0, 2, 4, 5}
    with pytest.raises(CalibrationError):
        select_frames(poses, 2, torch.zeros(6, dtype=torch.bool))


def test_shape_prior_is_a_plausible_gaussian():
    mean, precision = shape_prior(CalibrationConfig(prior_samples=512))
    assert mean.shape == (52,) and precision.shape == (52, 52)
    assert bool((torch.linalg.eigvalsh(precision) > 0).all())
    # the mean is an adult hand near the default one (within 10% in every length and radius)
    default = HandShape().to_vector()
    assert bool(((mean[:30] / default[:30] - 1).abs() < 0.1).all())


def test_bad_inputs_raise_typed_errors(scene):
    _, poses, points, mask = scene
    model = HandModel()
    with pytest.raises(ShapeError):
        calibrate_shape(model, points[0], mask[0])
    with pytest.raises(ShapeError):
        calibrate_shape(model, points, mask[:, :-1], poses=poses)
    with pytest.raises(ShapeError):
        calibrate_shape(model, points, mask, poses=poses[:-1])
    with pytest.raises(CalibrationError, match="none of the"):
        calibrate_shape(model, points, torch.zeros_like(mask), poses=poses)
    with pytest.raises(CalibrationError, match="indices"):
        calibrate_shape(model, points, mask, poses=poses, frames=torch.tensor([0, 99]))
    for bad in ({"frames": 0}, {"data_term": "icp"}, {"occupancy_iters": 0}, {"occupancy_softness": 0.0},
                {"occupancy_band": 0}, {"occupancy_cylinders": 1.5}, {"voxel_size": -0.003},
                {"occupancy_outliers": 0.5}):  # fmt: skip
        with pytest.raises(ValueError, match=next(iter(bad))):
            CalibrationConfig(**bad)
    urdf_model = HandModel(urdf=HandShape().to_urdf())
    with pytest.raises(ModelError, match="shape="):
        calibrate_shape(urdf_model, points, mask, poses=poses)


def test_calibration_moves_a_scaled_hand_towards_the_truth():
    true = _scaled_hand(2)
    model = HandModel.from_shape(true)
    poses = random_motion(model, 6, seed=4)
    points, mask, _ = simulate_voxels(model, poses, SimulationConfig(voxel_size=0.003))
    config = CalibrationConfig(frames=3, data_term="mixture", rounds=1, shape_iters=100)
    shape, info = calibrate_shape(HandModel(), points, mask, poses=poses, config=config)
    assert info.frames.shape == (3,) and info.poses.shape == (3, 27) and info.vector.shape == (52,)
    assert info.rounds == 1 and len(info.objective) == 1 and info.occupancy == []
    est, ref, start = shape.to_vector(), true.to_vector(), HandShape().to_vector()
    err, err0 = (est - ref)[:30].abs(), (start - ref)[:30].abs()
    # 1.31 mm from 1.49 mm (converged by 100 iterations; with the old occupied background's weights 1.18 mm at 25:
    # the mixture term is the weaker one, the default occupancy term below recovers the shape to 0.5 mm)
    assert float(err.mean()) < 0.9 * float(err0.mean())
    # positions are not estimated with free="sizes"
    torch.testing.assert_close(est[30:51], start[30:51], rtol=0, atol=1e-7)  # float32 rounding only


@pytest.mark.parametrize("outliers", [0.0, 0.05])
def test_occupancy_calibration_meets_the_issue_targets_on_three_frames(outliers):
    """The default data term: from the true poses of 3 frames, every length within 2 mm and radius within 1 mm
    (measured 0.43 / 0.28 mm worst, from 5.9 / 1.4 mm; the mixture above ends 5.6 / 1.0 mm worst), also with 5%
    clutter voxels: 0.47 / 0.25 mm (without the label-noise floor, ``occupancy_outliers=0``, 0.89 mm here and
    52 mm on 10 frames of such clutter)."""
    true = _scaled_hand(2)
    model = HandModel.from_shape(true)
    poses = random_motion(model, 6, seed=4)
    points, mask, _ = simulate_voxels(model, poses, SimulationConfig(voxel_size=0.003, outliers=outliers))
    config = CalibrationConfig(frames=3, occupancy_iters=40, voxel_size=0.003)
    shape, info = calibrate_shape(HandModel(), points, mask, poses=poses, config=config)
    assert info.rounds == 0 and info.objective == [] and len(info.occupancy) == 2
    assert info.occupancy[1] < 0.8 * info.occupancy[0]  # 0.177 from 0.260
    est, ref, start = shape.to_vector(), true.to_vector(), HandShape().to_vector()
    err = (est - ref).abs()
    assert float(err[:15].max()) < 0.7e-3 and float(err[15:30].max()) < 0.5e-3  # the issue's: 2 and 1 mm
    torch.testing.assert_close(est[30:51], start[30:51], rtol=0, atol=1e-7)
    # the final poses fit the voxels with the calibrated hand: keypoints near the true ones
    kp_err = (HandModel.from_shape(shape).keypoints(info.poses) - model.keypoints(poses[info.frames])).norm(dim=-1)
    assert float(kp_err.mean()) < 1.5e-3


def test_both_data_terms_run_the_mixture_then_the_occupancy():
    model = HandModel()
    poses = random_motion(model, 2, seed=1)
    points, mask, _ = simulate_voxels(model, poses, SimulationConfig(voxel_size=0.005))
    config = CalibrationConfig(data_term="both", rounds=1, shape_iters=2, occupancy_iters=3, voxel_size=0.005)
    _, info = calibrate_shape(model, points, mask, poses=poses, config=config)
    assert info.rounds == 1 and len(info.objective) == 1 and len(info.occupancy) == 2
    assert info.occupancy[1] <= info.occupancy[0]


@pytest.mark.slow
def test_calibration_recovers_a_randomly_scaled_hand(scene):
    """The issue's setting: 10 frames, true poses given, each length and radius scaled by 0.85-1.15."""
    true, poses, points, mask = scene
    shape, info = calibrate_shape(HandModel(), points, mask, poses=poses, config=CalibrationConfig(frames=10))
    assert info.frames.shape == (10,)
    est, ref, start = shape.to_vector(), true.to_vector(), HandShape().to_vector()
    err, err0 = (est - ref).abs(), (start - ref).abs()
    # the issue's targets: lengths within 2 mm, radii within 1 mm (measured 0.39 / 0.31 mm worst, 0.20 / 0.16 mm
    # mean, from 6.2 / 1.5 mm worst at the start; data_term="mixture" ends 3.3 / 0.76 mm worst)
    assert float(err[:15].max()) < 2e-3 and float(err[15:30].max()) < 1e-3
    assert float(err[:15].mean()) < 0.2 * float(err0[:15].mean())
    assert info.occupancy[1] < info.occupancy[0]


@pytest.mark.slow
def test_cli_calibrate_writes_a_shape_and_track_uses_it(tmp_path, capsys):
    """``torchhand calibrate`` on a simulated file of a scaled hand, started from the default hand."""
    from torchhand.cli import main

    true = _scaled_hand(1)
    true.save(tmp_path / "true.json")
    HandShape().save(tmp_path / "default.json")
    seq, out = tmp_path / "seq.h5", tmp_path / "shape.json"
    args = ["--motion", "random", "--frames", "5", "--hand", str(tmp_path / "true.json"), "--out", str(seq)]
    assert main(["simulate", *args]) == 0
    hand = ["--hand", str(tmp_path / "default.json"), "--override-hand"]
    assert main(["calibrate", str(seq), "--out", str(out), "--frames", "3", *hand]) == 0
    shape = HandShape.load(out)
    err = (shape.to_vector() - true.to_vector())[:30].abs()
    err0 = (HandShape().to_vector() - true.to_vector())[:30].abs()
    assert float(err.mean()) < float(err0.mean())
    assert "wrote" in capsys.readouterr().out
    assert main(["calibrate", str(seq), "--out", str(out), "--frames", "0", *hand]) == 1


def test_without_poses_each_chosen_frame_is_initialised():
    model = HandModel()
    poses = random_motion(model, 3, seed=1)
    points, mask, _ = simulate_voxels(model, poses, SimulationConfig(voxel_size=0.005))
    config = CalibrationConfig(rounds=1, shape_iters=2, occupancy_iters=2)
    shape, info = calibrate_shape(model, points, mask, frames=torch.tensor([0, 2]), config=config)
    assert info.frames.tolist() == [0, 2] and bool(torch.isfinite(info.vector).all())
    err = (model.keypoints(info.poses) - model.keypoints(poses[[0, 2]])).norm(dim=-1).mean()
    assert float(err) < 0.01  # found without a start, on the hand that made the voxels


def test_cylinder_sdf_is_the_signed_distance_to_a_flat_capped_cylinder():
    start, end, radius = torch.tensor([0.0, 0.0, 0.0]), torch.tensor([0.0, 0.0, 2.0]), torch.tensor(1.0)
    x = torch.tensor([[0.0, 0, 1], [0.5, 0, 1], [0, 0, 0.2], [3, 0, 1], [0, 0, 4], [2, 0, 3], [0, 0.5, -1]])
    expected = torch.tensor([-1.0, -0.5, -0.2, 2.0, 2.0, 2**0.5, 1.0])
    torch.testing.assert_close(cylinder_sdf(x, start, end, radius), expected)
    # any axis direction; broadcast over cylinders
    R = torch.linalg.qr(torch.randn(3, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64))[0]
    s2, e2 = torch.tensor([1.0, 2, 3], dtype=torch.float64), torch.tensor([1.0, 2, 5], dtype=torch.float64)
    rot = cylinder_sdf(x.double()[:, None] @ R.T + s2, torch.stack([s2, s2 + R[:, 2] * 4]), s2 + R @ (e2 - s2),
                       torch.tensor([1.0, 0.5], dtype=torch.float64))  # fmt: skip
    torch.testing.assert_close(rot[:, 0], expected.double())
    # finite gradients on the axis and on a rim edge
    pts = torch.tensor([[0.0, 0, 1], [1.0, 0, 2]], requires_grad=True)
    cylinder_sdf(pts, start, end, radius).sum().backward()
    assert bool(torch.isfinite(pts.grad).all())


def test_occupancy_cells_label_a_grid_around_the_voxels():
    v = 0.003
    phase = torch.tensor([0.0015, -0.001, 0.0])  # half a cell in x: the circular mean still finds the grid
    points = torch.zeros(2, 2, 3)
    points[0, 0] = phase + v * torch.tensor([10.0, 0, -3])
    points[1] = phase + v * torch.tensor([[0.0, 0, 0], [1, 0, 0]])
    mask = torch.tensor([[True, False], [True, True]])
    cells, occupied, valid = occupancy_cells(points, mask, v, band=1)
    assert valid.sum(1).tolist() == [27, 36] and occupied.sum(1).tolist() == [1, 2]
    assert not bool((occupied & ~valid).any())
    for b in range(2):
        c = cells[b][valid[b]]
        assert bool(occupied[b, : int(occupied[b].sum())].all())  # occupied cells first
        k = (c - phase) / v
        torch.testing.assert_close(k, k.round(), atol=1e-3, rtol=0)  # on the voxels' grid
        assert len(torch.unique(k.round().long(), dim=0)) == len(c)
        near = torch.cdist(c, points[b][mask[b]]).amin(1)
        assert bool((near < v * 3**0.5 * 1.01).all())  # within one cell (Chebyshev) of a voxel
    with pytest.raises(ValueError):
        occupancy_cells(points, mask, 0.0)
    with pytest.raises(ValueError):
        occupancy_cells(points, mask, v, band=0)


def test_occupancy_cross_entropy_is_the_logistic_one_with_a_floor():
    z = torch.linspace(-30, 30, 61, dtype=torch.float64)
    occupied = torch.arange(61) % 2 == 0
    plain = torch.nn.functional.binary_cross_entropy_with_logits(z, occupied.double(), reduction="none")
    torch.testing.assert_close(occupancy_cross_entropy(z, occupied), plain)
    eps = 1e-3
    robust = occupancy_cross_entropy(z, occupied, eps)
    p = eps + (1 - 2 * eps) * torch.sigmoid(z)
    torch.testing.assert_close(robust, -torch.where(occupied, p.log(), (1 - p).log()))
    assert float(robust.max()) <= -math.log(eps) + 1e-9 and float(plain.max()) > 29  # bounded against linear
    with pytest.raises(ValueError):
        occupancy_cross_entropy(z, occupied, 0.5)


def test_occupancy_cells_of_filled_solids_match_the_cylinders(scene):
    """The true hand's cylinders contain exactly the occupied cells: the occupancy term's optimum is the truth."""
    true, poses, points, mask = scene
    model = HandModel.from_shape(true)
    cells, occupied, valid = occupancy_cells(points[:3], mask[:3], 0.003)
    start, end, radius, _ = model.cylinders(poses[:3])
    d = cylinder_sdf(cells[:, :, None], start[:, None], end[:, None], radius).amin(-1)
    assert bool((d[occupied] < 1e-5).all()) and bool((d[valid & ~occupied] > 0).all())


def test_track_and_calibrate_is_tracking_then_calibrate_shape(scene, model64):
    """track_and_calibrate = track with the TrackConfig, then calibrate_shape from the tracked poses with the
    tracking's ECM settings (CalibrationConfig.ecm None); a CalibrationConfig.ecm given is kept."""
    from torchhand.estimate import ECMConfig, TrackConfig, track
    from torchhand.estimate.calibrate import track_and_calibrate

    poses, points, mask = (x[:4].double() if x.is_floating_point() else x[:4] for x in scene[1:])
    model = model64
    config = TrackConfig(ecm=ECMConfig(max_iters=8), velocity=False)
    calibration = CalibrationConfig(frames=2, occupancy_iters=3)
    shape, info = track_and_calibrate(
        model, points[None], mask[None], poses[:1], config=config, calibration=calibration
    )
    tracked = track(model, points[None], mask[None], poses[:1], config=config)
    manual = CalibrationConfig(frames=2, occupancy_iters=3, ecm=config.ecm)
    ref, ref_info = calibrate_shape(model, points, mask, poses=tracked.pose[0], config=manual)
    # calibrate_shape itself repeats only to rounding (L-BFGS's reductions): float64 here
    assert torch.equal(info.frames, ref_info.frames)
    torch.testing.assert_close(shape.to_vector(), ref.to_vector(), atol=1e-10, rtol=0)
    torch.testing.assert_close(info.poses, ref_info.poses, atol=1e-8, rtol=0)
    assert calibration.ecm is None  # the caller's config is not changed
    with pytest.raises(ShapeError, match="points"):
        track_and_calibrate(model, points, mask, poses[:1])  # one sequence: (1, T, N, 3)
