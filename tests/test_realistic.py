"""The realistic test hand: its SDF, voxels, silhouettes, how it differs from the cylinders, and the simulate glue."""

import pytest
import torch

from torchhand.errors import TorchhandError
from torchhand.estimate.em import ecm
from torchhand.eval.metrics import mean_keypoint_error
from torchhand.hand import motions
from torchhand.hand.model import HandModel
from torchhand.layout import PALM_T
from torchhand.observe import morphology
from torchhand.observe import realistic as R
from torchhand.observe.cameras import default_rig
from torchhand.observe.simulate import SimulationConfig, simulate_voxels

#: ECM from the true pose on the realistic hand's 4 mm voxels, these 5 wave frames: measured 4.38-4.61 mm per
#: frame (mean 4.50 mm); the bounds leave room for round-off across platforms, not for a different hand
BOUND_MEAN_MM, BOUND_MAX_MM = 5.0, 5.5
#: tracking these 6 wave frames on the 8-camera, 128-pixel hull at 4 mm: measured mean 3.23 mm, worst 4.10 mm
HULL_BOUND_MEAN_MM, HULL_BOUND_MAX_MM = 4.0, 5.0


@pytest.fixture(scope="module")
def model():
    return HandModel()


@pytest.fixture(scope="module")
def wave(model):
    return motions.wave(model, 30)[::6]  # 5 frames of varied flexion


def test_sdf_sign_on_known_points(model):
    pose = model.rest_pose(1)
    kp = model.keypoints(pose)[0]
    hand = R.realistic_hand(model, pose)
    palm_centre = pose[0, PALM_T]
    mid = (kp[10] + kp[11]) / 2  # middle finger's middle phalanx, on its axis
    r = float(model.cylinder_radius[model.cylinder_segment == 8])  # its model radius
    side = torch.tensor([1.0, 0.0, 0.0])  # across the finger (the finger runs along +y at rest)
    up = torch.tensor([0.0, 0.0, 1.0])
    inside = torch.stack([palm_centre, mid, mid + 0.8 * r * up, (kp[5] + kp[6]) / 2, (kp[1] + kp[2]) / 2])
    outside = torch.stack([
        palm_centre + 0.03 * up,  # 3 cm above the palm (the palm is about 13 mm thick each side)
        mid + 1.3 * r * up,
        kp[12] + torch.tensor([0.0, 0.004, 0.0]),  # beyond the middle fingertip
        (kp[9] + kp[13]) / 2 + torch.tensor([0.0, 0.06, 0.0]),  # beyond the fingertips' line
        mid + 1.15 * r * side,  # beside the middle finger, 2 mm short of the ring finger
        kp[0] - torch.tensor([0.0, 0.02, 0.0]),  # below the wrist
    ])  # fmt: skip
    d_in = R.hand_sdf(hand, inside[None])[0]
    d_out = R.hand_sdf(hand, outside[None])[0]
    assert (d_in < 0).all(), d_in
    assert (d_out > 0).all(), d_out
    # the distance is metric: on the finger's axis, about the tapered radius inside
    taper = R.TAPER_START + (R.TAPER_END - R.TAPER_START) * 0.5
    assert abs(float(d_in[1]) + taper * r) < 5e-4


def test_bad_config():
    with pytest.raises(TorchhandError, match="hand_model"):
        SimulationConfig(hand_model="mesh")
    with pytest.raises(TorchhandError, match="wrist"):
        SimulationConfig(hand_model="realistic", wrist=True)


def test_voxels_on_lattice_inside_and_larger_than_cylinders(model, wave):
    vs = 0.004
    pts, mask, labels = R.realistic_voxels(model, wave, vs)
    idx = pts[mask] / vs
    assert (idx - idx.round()).abs().max() < 1e-3  # on the world lattice voxel_size * (i, j, k)
    hand = R.realistic_hand(model, wave)
    d = R.hand_sdf(hand, pts)
    assert (d[mask] < 0).all()
    assert set(labels[mask].unique().tolist()) == set(range(16))
    # a voxel appears once per frame
    for t in range(wave.shape[0]):
        keys = torch.round(pts[t, mask[t]] / vs).long()
        assert torch.unique(keys, dim=0).shape[0] == keys.shape[0]
    # the same lattice filled exhaustively (no block cull) finds the same voxels
    lo, hi = hand.take(torch.tensor([0])).bounds(vs)
    axes = [torch.arange(int(torch.floor(lo[0, k] / vs)), int(torch.ceil(hi[0, k] / vs)) + 1) for k in range(3)]
    grid = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3).float() * vs
    full = grid[R.hand_sdf(hand.take(torch.tensor([0])), grid[None])[0] < 0]
    assert full.shape[0] == int(mask[0].sum())
    # against the model's cylinders: measured 1.33-1.35x the voxels at 3-4 mm (thicker digit bases, rounded
    # ends, a fleshier palm and the blends); the box around the voxels measured -4..+8 mm per axis against the
    # cylinders (frame 0: -4, +4, +8 mm: the thicker palm)
    cp, cm, _ = simulate_voxels(model, wave, SimulationConfig(voxel_size=vs))
    ratio = mask.sum(1).float() / cm.sum(1).float()
    assert ((ratio > 1.25) & (ratio < 1.45)).all(), ratio
    for t in range(wave.shape[0]):
        ext_r = pts[t, mask[t]].amax(0) - pts[t, mask[t]].amin(0)
        ext_c = cp[t, cm[t]].amax(0) - cp[t, cm[t]].amin(0)
        grow = ext_r - ext_c
        assert (grow > -1.5 * vs).all() and (grow < 0.03).all() and float(grow.amax()) >= vs, grow


def test_silhouettes_hold_the_voxels(model, wave):
    poses = wave[:2]
    cams = default_rig(3, 0.45, 64, center=poses[:, PALM_T].mean(0).double()).to(dtype=poses.dtype)
    sil = R.render_realistic(model, poses, cams)
    assert sil.shape == (2, 3, 64, 64) and sil.dtype == torch.bool
    assert (sil.flatten(2).sum(-1) > 100).all()
    pts, mask, _ = R.realistic_voxels(model, poses, 0.004)
    # every interior voxel centre projects onto the silhouette, to within one pixel of rounding
    grown = morphology.dilate(sil, 1)
    for t in range(2):
        p = pts[t, mask[t]]
        uv, depth = cams.project(p)
        u = uv[..., 0].round().long().clamp(0, 63)
        v = uv[..., 1].round().long().clamp(0, 63)
        for c in range(3):
            assert grown[t, c, v[c], u[c]].all()
    # and the silhouettes hold no more than the surface's projection: pixels on are near a projected voxel
    dense, dmask, _ = R.realistic_voxels(model, poses[:1], 0.002)
    uv, _ = cams.project(dense[0, dmask[0]])
    proj = torch.zeros(3, 64, 64, dtype=torch.bool)
    for c in range(3):
        u = uv[c, :, 0].round().long().clamp(0, 63)
        v = uv[c, :, 1].round().long().clamp(0, 63)
        proj[c, v, u] = True
    assert (sil[0] & ~morphology.dilate(proj[None], 1)[0]).sum() == 0
    assert (proj & ~morphology.dilate(sil[:1], 1)[0]).sum() == 0


def test_fit_from_true_pose_is_a_few_mm_off(model, wave):
    pts, mask, _ = R.realistic_voxels(model, wave, 0.004)
    fit, _, _ = ecm(model, pts, mask, wave)
    err = mean_keypoint_error(model.keypoints(fit), model.keypoints(wave)) * 1e3
    cp, cm, _ = simulate_voxels(model, wave, SimulationConfig(voxel_size=0.004))
    fit_c, _, _ = ecm(model, cp, cm, wave)
    err_c = mean_keypoint_error(model.keypoints(fit_c), model.keypoints(wave)) * 1e3
    # measured on these 5 frames: see the bounds; the cylinders fit to well under a millimetre
    assert float(err_c.mean()) < 1.0
    assert 3.5 < float(err.mean()) < BOUND_MEAN_MM, err
    assert float(err.max()) < BOUND_MAX_MM, err


def test_simulate_cli_writes_a_readable_file(tmp_path, capsys):
    from torchhand.cli import main
    from torchhand.data import read_sequence

    out = tmp_path / "real.h5"
    args = ["simulate", "--hand-model", "realistic", "--frames", "5", "--cameras", "2", "--resolution", "40"]
    assert main([*args, "--voxel-size", "0.006", "--out", str(out)]) == 0
    seq = read_sequence(out)
    assert seq.num_frames == 5 and seq.silhouettes.shape == (5, 2, 40, 40)
    assert seq.meta["hand_model"] == "realistic"
    assert seq.points is not None and int(seq.mask.sum(1).min()) > 100
    assert "wrote" in capsys.readouterr().out


@pytest.mark.slow
def test_end_to_end_hull_of_the_realistic_hand(model, tmp_path):
    """simulate_sequence -> file -> carve -> track on an 8-camera hull of the realistic hand."""
    from torchhand.data import read_sequence, write_sequence
    from torchhand.data.pipeline import load_for_tracking, simulate_sequence, stack_inputs
    from torchhand.estimate import track

    truth = motions.wave(model, 30)[:6]
    config = SimulationConfig(voxel_size=0.004, voxels="none", cameras=8, resolution=128, hand_model="realistic")
    write_sequence(tmp_path / "real.h5", simulate_sequence(model, truth, config))
    item = load_for_tracking(tmp_path / "real.h5", init="pose", voxel_size=0.004)
    points, mask, start = stack_inputs([item], "pose", model.device, model.dtype)
    result = track(model, points, mask, **start)
    err = mean_keypoint_error(result.keypoints[0], read_sequence(tmp_path / "real.h5").keypoints) * 1e3
    # the cylinders' own 8-camera hull tracks the 30-frame wave to 2.3 mm mean (README)
    assert float(err.mean()) < HULL_BOUND_MEAN_MM and float(err.max()) < HULL_BOUND_MAX_MM, err
