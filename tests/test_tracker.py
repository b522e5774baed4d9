import pytest
import torch

from torchhand import so3
from torchhand.estimate.em import ECMConfig, ecm
from torchhand.estimate.health import HealthConfig
from torchhand.estimate.initialization import InitConfig
from torchhand.estimate.track_config import TrackConfig
from torchhand.estimate.tracker import predict_constant_velocity, sequence_voxel_size, track
from torchhand.hand import motions
from torchhand.hand.model import HandModel
from torchhand.layout import JOINTS, NUM_JOINTS, NUM_KEYPOINTS, NUM_PARAMS, PALM_R, PALM_T

from .conftest import fill_frames


def _constant_velocity_poses(model, n=4, seed=0):
    """Three poses of a constant-velocity motion per element: translation and joint angles step by ``v``, the
    palm rotation by the same world rotation ``Delta`` (``R_t = Delta^t R_0``)."""
    g = torch.Generator().manual_seed(seed)
    mid = 0.5 * (model.lower[JOINTS] + model.upper[JOINTS])
    span = model.upper[JOINTS] - model.lower[JOINTS]
    p0 = model.rest_pose(n)
    p0[:, PALM_T] = 0.1 * torch.randn(n, 3, generator=g, dtype=torch.float64)
    p0[:, PALM_R] = torch.randn(n, 3, generator=g, dtype=torch.float64)
    p0[:, JOINTS] = mid + 0.1 * span * (2 * torch.rand(n, NUM_JOINTS, generator=g, dtype=torch.float64) - 1)
    v = torch.zeros(n, NUM_PARAMS, dtype=torch.float64)
    v[:, PALM_T] = 0.01 * torch.randn(n, 3, generator=g, dtype=torch.float64)
    v[:, JOINTS] = 0.1 * span * (2 * torch.rand(n, NUM_JOINTS, generator=g, dtype=torch.float64) - 1)
    delta = so3.exp(0.4 * torch.randn(n, 3, generator=g, dtype=torch.float64))
    poses = [p0]
    for _ in range(2):
        p = poses[-1] + v
        p[:, PALM_R] = so3.log(delta @ so3.exp(poses[-1][:, PALM_R]))
        poses.append(p)
    return poses


def test_predict_constant_velocity_known_answer(model):
    p0, p1, p2 = _constant_velocity_poses(model)
    pred = predict_constant_velocity(model, p1, p0)
    assert pred.shape == p2.shape
    assert torch.allclose(pred[:, PALM_T], p2[:, PALM_T], atol=1e-12)
    assert torch.allclose(pred[:, JOINTS], p2[:, JOINTS], atol=1e-12)
    # the rotation continues on the manifold: R_2 = Delta^2 R_0
    assert torch.allclose(so3.exp(pred[:, PALM_R]), so3.exp(p2[:, PALM_R]), atol=1e-10)
    # which extrapolating the axis-angle vectors would not give
    naive = 2 * p1[:, PALM_R] - p0[:, PALM_R]
    assert ((so3.exp(naive) - so3.exp(p2[:, PALM_R])).abs().amax((-1, -2)) > 1e-3).all()
    # inputs untouched
    p0b, p1b, _ = _constant_velocity_poses(model)
    assert torch.equal(p0, p0b) and torch.equal(p1, p1b)


def test_predict_constant_velocity_keeps_joint_limits(model):
    p0, p1, _ = _constant_velocity_poses(model, n=2, seed=1)
    p1 = p1.clone()
    p0 = p0.clone()
    p1[:, JOINTS] = model.upper[JOINTS]  # moving towards the upper limits: the prediction would pass them
    p0[:, JOINTS] = model.upper[JOINTS] - 0.2
    pred = predict_constant_velocity(model, p1, p0)
    assert torch.equal(pred[:, JOINTS], model.upper[JOINTS].expand(2, -1))
    # the palm is not limited
    assert torch.allclose(pred[:, PALM_T], 2 * p1[:, PALM_T] - p0[:, PALM_T], atol=1e-12)
    # at rest (two equal poses) the prediction is the pose itself
    assert torch.allclose(predict_constant_velocity(model, p1, p1), model.clamp(p1), atol=1e-12)


def test_track_short_sequences_padded(model):
    gt = motions.wave(model, 50)[:10]
    pts, mask, _ = fill_frames(model, gt)
    # two sequences: the second is the first shifted, with its last two frames missing (padding)
    pts2 = torch.stack([pts, pts + 0.01])
    mask2 = torch.stack([mask, mask.clone()])
    mask2[1, -2:] = False
    init = torch.stack([gt[0], gt[0]])
    init[1, PALM_T] += 0.01
    res = track(model, pts2, mask2, init_pose=init)
    assert res.pose.shape == (2, 10, NUM_PARAMS) and res.keypoints.shape == (2, 10, NUM_KEYPOINTS, 3)
    assert res.empty[1, -2:].all() and not res.empty[0].any()
    assert torch.equal(res.pose[1, -1], res.pose[1, -3])
    err = (res.keypoints[0] - model.keypoints(gt)).norm(dim=-1).mean()
    assert err < 0.002
    single = track(model, pts[None], mask[None], init_pose=gt[:1])
    assert torch.allclose(single.pose[0], res.pose[0], atol=1e-6)


def test_track_from_keypoints(model):
    gt = motions.wave(model, 50)[:4]
    pts, mask, _ = fill_frames(model, gt)
    res = track(model, pts[None], mask[None], init_keypoints=model.keypoints(gt[:1]))
    assert (res.keypoints[0] - model.keypoints(gt)).norm(dim=-1).mean() < 0.002
    with pytest.raises(ValueError):
        track(model, pts[None], mask[None])


@pytest.mark.slow
@pytest.mark.parametrize("method", ["exact", "paper"])
def test_wave_end_to_end(method):
    model = HandModel()
    gt = motions.wave(model, 50)
    pts, mask, _ = fill_frames(model, gt, 0.003)
    # each method with its protocol: the paper's warm start (previous estimate) for the paper's M-step
    cfg = TrackConfig(ecm=ECMConfig(method=method), velocity=method == "exact")
    res = track(model, pts[None], mask[None], init_pose=gt[:1], config=cfg)
    err = (res.keypoints[0] - model.keypoints(gt)).norm(dim=-1).mean(-1)
    assert err.mean() < (0.002 if method == "exact" else 0.003)
    assert err.max() < 0.005


#: a small multi-start for the tracker tests
_TINY = dict(modes=("open", "relaxed"), spread_deg=(), uniform=4, screen_keep=12, keep=3, finalists=1)


def _wave_frames(model, frames=4, voxel_size=0.005):
    gt = motions.wave(model, 50)[:frames].clone()
    gt[:, PALM_T] += gt.new_tensor([0.1, 0.0, 0.4])
    pts, mask, _ = fill_frames(model, gt, voxel_size)
    return gt, pts, mask


def test_track_init_auto_matches_the_true_start(model):
    gt, pts, mask = _wave_frames(model, 3)
    ref = track(model, pts[None], mask[None], init_pose=gt[:1])
    res = track(model, pts[None], mask[None], init="auto", config=TrackConfig(init=InitConfig(**_TINY)))
    err = (res.keypoints[0] - model.keypoints(gt)).norm(dim=-1).mean(-1)
    err_ref = (ref.keypoints[0] - model.keypoints(gt)).norm(dim=-1).mean(-1)
    assert (err < 3e-3).all() and (err - err_ref).abs().max() < 1e-3
    assert res.health.shape == res.reinitialized.shape == (1, 3) and not res.reinitialized.any()
    assert (res.health > 0).all()


def test_track_recovers_after_a_jump(model):
    gt, pts, mask = _wave_frames(model, 5)
    gt[3:, 0] += 0.10  # the hand jumps 10 cm and turns over between frames 2 and 3
    turn = gt.new_tensor([[2.5, 0.0, 0.0]]).expand(2, 3)
    gt[3:, PALM_R] = so3.log(so3.exp(turn) @ so3.exp(gt[3:, PALM_R]))
    pts, mask, _ = fill_frames(model, gt, 0.005)
    config = TrackConfig(init=InitConfig(**_TINY))
    lost = track(model, pts[None], mask[None], init_pose=gt[:1], config=config)
    err_lost = (lost.keypoints[0] - model.keypoints(gt)).norm(dim=-1).mean(-1)
    assert err_lost[3] > 0.01 and lost.health[0, 3] < 0  # judged lost, not re-initialised
    assert not lost.reinitialized.any()
    res = track(
        model, pts[None], mask[None], init_pose=gt[:1], config=TrackConfig(init=InitConfig(**_TINY), recover=True)
    )
    err = (res.keypoints[0] - model.keypoints(gt)).norm(dim=-1).mean(-1)
    assert res.reinitialized[0].tolist() == [False, False, False, True, False]
    assert (err < 3e-3).all() and res.health[0, 3] >= 0


def test_track_init_errors(model):
    gt, pts, mask = _wave_frames(model, 1)
    with pytest.raises(ValueError, match="exactly one"):
        track(model, pts[None], mask[None], init_pose=gt[:1], init="auto")
    with pytest.raises(ValueError, match="exactly one"):
        track(model, pts[None], mask[None])
    with pytest.raises(ValueError, match="init"):
        track(model, pts[None], mask[None], init="given")


@pytest.mark.slow
def test_cli_track_init_auto_on_silhouettes_without_ground_truth(tmp_path, capsys):
    import h5py

    from torchhand.cli import main
    from torchhand.data import read_result, read_sequence

    seq = tmp_path / "s.h5"
    args = ["simulate", "--motion", "random", "--frames", "4", "--voxels", "none", "--voxel-size", "0.004"]
    assert main([*args, "--resolution", "128", "--out", str(seq)]) == 0
    truth = read_sequence(seq).keypoints
    with h5py.File(seq, "a") as f:  # silhouettes and cameras only, as real data come
        for name in ("pose", "keypoints", "labels", "points", "mask"):
            if name in f:
                del f[name]
    capsys.readouterr()
    res = tmp_path / "r.h5"
    assert main(["track", str(seq), "--out", str(res), "--voxel-size", "0.004"]) == 0
    out = capsys.readouterr().out
    assert "frame 0 initialised automatically" in out and "mean keypoint error" not in out
    r = read_result(res)
    assert r["attrs"]["init"] == "auto" and r["pose"].shape == (4, 27)
    assert r["health"].shape == r["reinitialized"].shape == (4,)
    err = (r["keypoints"] - truth).norm(dim=-1).mean(-1)
    assert (err < 0.012).all(), err


def test_track_is_a_loop_of_ecm_fits_from_the_previous_pose(model):
    """Without the velocity (the paper's warm start) tracking is ECM frame after frame, each from the previous
    frame's pose and mixing weights, at the sequence's voxel size: the tracker against that naive loop."""
    gt = motions.wave(model, 50)[:4]
    pts, mask, _ = fill_frames(model, gt)
    res = track(model, pts[None], mask[None], init_pose=gt[:1], config=TrackConfig(velocity=False))
    cfg = ECMConfig(voxel_size=sequence_voxel_size(pts[None], mask[None]))
    pose, lw = model.clamp(gt[:1]), None
    for t in range(4):
        pose, lw, info = ecm(model, pts[t : t + 1], mask[t : t + 1], pose, lw, cfg)
        assert torch.equal(res.pose[0, t], pose[0]) and torch.equal(res.iterations[0, t], info.iterations[0])
    assert torch.equal(res.weights[0, -1], info.weights[0])


def test_track_carries_fit_quality_and_recovers_frames_it_flags_lost(model):
    """Frame 2's voxels moved 1 m away: its fit stays where the hand was, with a quality near 0 (lost) where the
    other frames' are high. Recovery triggers on that flag alone (a health monitor that never judges a frame lost)
    and the re-initialised frames carry the recovered fit's quality."""
    gt, pts, mask = _wave_frames(model, 4)
    pts = pts.clone()
    pts[2] += pts.new_tensor([1.0, 0.0, 0.0])
    res = track(model, pts[None], mask[None], init_pose=gt[:1])
    assert res.quality.shape == res.lost.shape == (1, 4) and res.lost.dtype == torch.bool
    assert res.lost[0].tolist() == [False, False, True, False]
    assert res.quality[0, 2] < 0.05 and (res.quality[0, [0, 1, 3]] > 0.6).all()
    assert not res.reinitialized.any()
    blind = HealthConfig(max_deficit=1e9, max_outlier=1e9, max_unsupported=1e9)
    config = TrackConfig(init=InitConfig(**_TINY), recover=True, health=blind)
    rec = track(model, pts[None], mask[None], init_pose=gt[:1], config=config)
    assert (rec.health >= 0).all()  # the health score judged nothing lost
    # frame 2 re-initialised 1 m away, frame 3 back again: both found, neither lost any more
    assert rec.reinitialized[0].tolist() == [False, False, True, True]
    assert not rec.lost.any() and (rec.quality > 0.6).all()
    moved = gt.clone()
    moved[2, PALM_T] += moved.new_tensor([1.0, 0.0, 0.0])
    err = (rec.keypoints[0] - model.keypoints(moved)).norm(dim=-1).mean(-1)
    assert (err < 3e-3).all(), err
    one = rec.sequence(0)
    assert torch.equal(one.quality, rec.quality) and torch.equal(one.lost, rec.lost)


def test_track_recovers_a_first_frame_started_off_the_voxels(model):
    """The health score has no level at a sequence's first frame; the fit's quality judges it: a start 1 m off
    the voxels is lost, and recovered with ``recover``."""
    gt, pts, mask = _wave_frames(model, 2)
    off = gt[:1].clone()
    off[:, PALM_T] += off.new_tensor([1.0, 0.0, 0.0])
    res = track(model, pts[None], mask[None], init_pose=off)
    assert res.lost[0, 0] and res.health[0, 0] == 1
    rec = track(model, pts[None], mask[None], init_pose=off, config=TrackConfig(init=InitConfig(**_TINY), recover=True))
    assert rec.reinitialized[0, 0] and not rec.lost.any()
    err = (rec.keypoints[0] - model.keypoints(gt)).norm(dim=-1).mean(-1)
    assert (err < 3e-3).all(), err
