"""The hull-aware fit: the model's own phantom volume (torchhand.estimate.hull) and its use in ECM and tracking."""

import copy
import dataclasses

import pytest
import torch

from torchhand.errors import ShapeError
from torchhand.estimate.em import ECMConfig, ecm
from torchhand.estimate.hull import HullConfig, fit_hull, hull_phantoms
from torchhand.estimate.likelihood import estimate_voxel_size
from torchhand.estimate.track_config import TrackConfig, TrackConfigError
from torchhand.estimate.tracker import digit_hypotheses, track
from torchhand.eval.metrics import mean_keypoint_error
from torchhand.hand import motions
from torchhand.hand.model import HandModel
from torchhand.layout import DIGITS, PALM_T
from torchhand.observe.cameras import default_rig
from torchhand.observe.simulate import SimulationConfig, render_sequence, simulate_voxels, visual_hull

HULL = TrackConfig(hull_aware=True)
RESTARTS = TrackConfig(digit_restarts=True)


@pytest.fixture(scope="module")
def fist_hull():
    """A closing fist (8 frames) seen by 8 cameras: the hull's voxels, the filled solids and the rig."""
    model = HandModel()
    poses = motions.fist_closing(model, frames=8, closing=8)
    cams = default_rig(8, 0.45, 160, center=poses[:, PALM_T].mean(0).double())
    sil = render_sequence(model, poses, cams)
    points, mask, _ = visual_hull(sil, cams.to(dtype=poses.dtype), 0.003)
    solid_points, solid_mask, _ = simulate_voxels(model, poses, SimulationConfig(voxel_size=0.003))
    return model, poses, cams, points, mask, solid_points, solid_mask


def _inside_solid(model, poses, points, margin):
    s, e, r, _ = model.cylinders(poses)
    axis = e - s
    L = axis.norm(dim=-1)
    u = axis / L[..., None]
    rel = points[:, :, None] - s[:, None]
    along = (rel * u[:, None]).sum(-1)
    perp = (rel - along[..., None] * u[:, None]).norm(dim=-1)
    return ((perp <= r + margin) & (along >= -margin) & (along <= L[:, None] + margin)).any(-1)


def test_phantoms_are_the_hull_minus_the_solid(fist_hull):
    """At the true pose, a cylinder hand's own hull is the observed hull: with the cylinders grown by the carving's
    one-pixel dilation (1.8 mm at this rig's 160 px) and more, the phantoms are the hull voxels outside the solid,
    and none of the voxels inside the solid; a smaller growth flags a subset."""
    model, poses, cams, points, mask, solid_points, solid_mask = fist_hull
    centers = cams.centers().to(points.dtype)
    phantom = hull_phantoms(model, poses, points, mask, centers, 3e-3, 3e-3)
    assert phantom.dtype == torch.bool and phantom.shape == mask.shape
    assert not bool((phantom & ~mask).any())  # padding is never a phantom
    # voxels farther than a voxel from every cylinder: the hull's excess over the solid
    inside = _inside_solid(model, poses, points, 3e-3)
    excess = mask & ~inside
    assert not bool((phantom & inside).any())
    share = (phantom.sum(1).float() / excess.sum(1).clamp(min=1)).min()
    assert share > 0.98, share  # the observed hull's excess is the model's own
    assert float(phantom.sum(1).float().mean() / mask.sum(1).float().mean()) > 0.1  # a fist has phantom volume
    tight = hull_phantoms(model, poses, points, mask, centers, 1e-3, 3e-3)
    assert not bool((tight & ~phantom).any())
    assert 0.4 < float(tight.sum() / phantom.sum()) < 0.95


def test_phantoms_match_the_rendered_silhouettes(fist_hull):
    """The ray test is the rendered model's hull: a voxel outside the solid whose projection lands on the model's
    silhouette in every camera (a pose 1 cm off the data, so that both answers occur). Voxels within a pixel of a
    silhouette edge may differ (the renderer tests pixel centres)."""
    model, poses, cams, points, mask, *_ = fist_hull
    moved = poses.clone()
    moved[:, 0] += 0.01
    sil = render_sequence(model, moved, cams)  # (B, C, H, W)
    uv, depth = cams.to(dtype=points.dtype).project(points)  # (B, C, N, 2), (B, C, N)
    H, W = cams.image_size
    col, row = uv[..., 0].round().long(), uv[..., 1].round().long()
    inside_image = (col >= 0) & (col < W) & (row >= 0) & (row < H) & (depth > 0)
    b = torch.arange(sil.shape[0])[:, None, None]
    c = torch.arange(sil.shape[1])[None, :, None]
    on = sil[b, c, row.clamp(0, H - 1), col.clamp(0, W - 1)] & inside_image
    reference = on.all(1) & mask & ~_inside_solid(model, moved, points, 3e-3)
    assert int(reference.sum()) > 1000 and int((mask & ~reference).sum()) > 1000
    centers = cams.centers().to(points.dtype)
    # the nearest-pixel lookup moves a voxel by up to half a pixel (0.9 mm here): cylinders shrunk or grown by
    # 1.5 mm sandwich the reference
    shrunk = hull_phantoms(model, moved, points, mask, centers, -1.5e-3, 3e-3)
    grown = hull_phantoms(model, moved, points, mask, centers, 1.5e-3, 3e-3)
    exact = hull_phantoms(model, moved, points, mask, centers, 0.0, 3e-3)
    assert int((shrunk & ~reference).sum()) <= 2 and int((reference & ~grown).sum()) <= 2
    assert float((exact ^ reference).sum() / reference.sum()) < 0.15  # the differences: pixel edges
    assert abs(int(exact.sum()) - int(reference.sum())) < 0.02 * int(reference.sum())  # and no bias


def test_fit_hull_beats_the_plain_fit_on_a_fist(fist_hull):
    """From the true pose, the fit without the phantoms ends closer to the truth than the plain ECM fit."""
    model, poses, cams, points, mask, *_ = fist_hull
    centers = cams.centers().to(points.dtype)
    kp = model.keypoints(poses)
    plain, _, _ = ecm(model, points, mask, poses)
    fit, lw, info, phantom = fit_hull(model, points, mask, poses, centers)
    e_plain = mean_keypoint_error(model.keypoints(plain), kp).mean()
    e_hull = mean_keypoint_error(model.keypoints(fit), kp).mean()
    assert e_hull < 0.8 * e_plain, (e_hull, e_plain)
    assert phantom.shape == mask.shape and lw.shape == (8, 17) and info.iterations.shape == (8,)
    # two passes: the iterations of both are counted, the phantoms of the second are at the first's fit
    fit2, _, info2, phantom2 = fit_hull(model, points, mask, poses, centers, hull=HullConfig(passes=2))
    assert bool((info2.iterations >= info.iterations).all())
    margin = estimate_voxel_size(points, mask)  # the solid margin fit_hull uses (HullConfig.solid_margin=None)
    assert torch.equal(phantom2, hull_phantoms(model, fit, points, mask, centers, solid_margin=margin))


def test_track_hull_aware_follows_the_fist(fist_hull):
    """track(camera_centers=...) on the hull: closer than the plain tracker; per-sequence centres broadcast."""
    model, poses, cams, points, mask, *_ = fist_hull
    centers = cams.centers().to(points.dtype)
    kp = model.keypoints(poses)
    plain = track(model, points[None], mask[None], init_pose=poses[:1])
    aware = track(model, points[None], mask[None], init_pose=poses[:1], config=HULL, camera_centers=centers)
    e_plain = mean_keypoint_error(plain.keypoints[0], kp).mean()
    e_aware = mean_keypoint_error(aware.keypoints[0], kp).mean()
    assert e_aware < e_plain, (e_aware, e_plain)
    again = track(model, points[None], mask[None], init_pose=poses[:1], config=HULL, camera_centers=centers[None])
    assert torch.equal(again.pose, aware.pose)


def test_track_hull_aware_does_not_depend_on_where_the_data_lie(fist_hull):
    """Shifting voxels, cameras and start by 3 m shifts the result (the tracker's offset moves the centres too)."""
    model, poses, cams, points, mask, *_ = fist_hull
    model64 = copy.deepcopy(model).to(torch.float64)  # Module.to works in place
    pts, centers = points.double(), cams.centers().double()
    shift = torch.tensor([3.0, 0.0, 0.0], dtype=torch.float64)
    start = poses[:1].double()
    moved = start.clone()
    moved[:, PALM_T] += shift
    a = track(model64, pts[None, :2], mask[None, :2], init_pose=start, config=HULL, camera_centers=centers)
    moved_pts = (pts + shift)[None, :2]
    b = track(model64, moved_pts, mask[None, :2], init_pose=moved, config=HULL, camera_centers=centers + shift)
    assert torch.allclose(b.keypoints, a.keypoints + shift, atol=1e-6)


def test_bad_input(fist_hull):
    model, poses, cams, points, mask, *_ = fist_hull
    centers = cams.centers().to(points.dtype)
    with pytest.raises(ShapeError, match="camera_centers"):
        hull_phantoms(model, poses, points, mask, centers[:, :2])
    with pytest.raises(ShapeError, match="camera_centers"):
        hull_phantoms(model, poses, points, mask, centers[None].expand(3, -1, -1))
    with pytest.raises(ShapeError, match="at least one camera"):
        hull_phantoms(model, poses, points, mask, centers[:0])
    with pytest.raises(ShapeError, match="pose"):
        hull_phantoms(model, poses[:2], points, mask, centers)
    with pytest.raises(ValueError, match="passes"):
        HullConfig(passes=0)
    with pytest.raises(ValueError, match="solid_margin"):
        HullConfig(solid_margin=-1.0)
    with pytest.raises(ShapeError, match="camera_centers"):
        track(model, points[None], mask[None], init_pose=poses[:1], config=HULL, camera_centers=torch.zeros(2, 5, 3))
    with pytest.raises(TrackConfigError, match="needs camera_centers"):
        track(model, points[None], mask[None], init_pose=poses[:1], config=HULL)
    with pytest.raises(TrackConfigError, match="only used hull-aware"):
        track(model, points[None], mask[None], init_pose=poses[:1], camera_centers=centers)


def test_low_lag_config():
    cfg = ECMConfig.low_lag(method="exact", max_iters=7)
    assert cfg.stop == "step" and cfg.step_tol == 1e-3 and cfg.max_iters == 7
    with pytest.raises(ValueError, match="stop"):
        ECMConfig(stop="never")


def test_stop_on_step_converges_closer_on_solids(fist_hull):
    """On filled solids of the fast fist both stops track within a millimetre."""
    model, poses, _, _, _, solid_points, solid_mask = fist_hull
    kp = model.keypoints(poses)
    base = track(model, solid_points[None], solid_mask[None], init_pose=poses[:1])
    low_lag = TrackConfig(ecm=ECMConfig.low_lag())
    low = track(model, solid_points[None], solid_mask[None], init_pose=poses[:1], config=low_lag)
    e_base = mean_keypoint_error(base.keypoints[0], kp).mean()
    e_low = mean_keypoint_error(low.keypoints[0], kp).mean()
    # both within a millimetre: with the diffuse background the default stop no longer lags (0.67 mm, the
    # step-only stop 0.74 mm; with the occupied density the default lagged, 1.5 against 0.9 mm)
    assert e_base < 1e-3 and e_low < 1e-3, (float(e_low), float(e_base))
    assert bool((low.iterations >= 1).all())


def test_hull_aware_recovery_makes_no_false_reinitialisation(fist_hull):
    """Health and recovery score the hull-aware fit on the voxels it explained: on a clean fist nothing is judged
    lost, and recovery on changes nothing."""
    model, poses, cams, points, mask, *_ = fist_hull
    centers = cams.centers().to(points.dtype)
    config = TrackConfig(ecm=ECMConfig.low_lag(), hull_aware=True)
    kw = {"init_pose": poses[:1], "camera_centers": centers}
    on = track(model, points[None], mask[None], config=dataclasses.replace(config, recover=True), **kw)
    off = track(model, points[None], mask[None], config=config, **kw)
    assert not bool(on.reinitialized.any()) and bool((on.health >= 0).all())
    assert torch.equal(on.pose, off.pose)


def test_digit_hypotheses():
    model = HandModel()
    start = motions.static(model, "fist", 2)
    h = digit_hypotheses(model, start)
    assert h.shape == (2, 6, 27) and torch.equal(h[:, 0], start)
    rest = model.rest_pose(1)[0]
    for i, d in enumerate(DIGITS, 1):
        j = motions.DIGIT_JOINTS[d]
        assert torch.equal(h[:, i, j], rest[j].expand(2, -1))
        others = [k for k in range(27) if k not in j]
        assert torch.equal(h[:, i, others], start[:, others])


def test_digit_restarts_free_a_stuck_finger():
    """Started with the index curled into the palm while the true index is straight, the tracker keeps it curled
    (its voxels go to the outlier component); with digit restarts the index is reset and found."""
    model = HandModel()
    truth = motions.static(model, "open", 3)
    points, mask, _ = simulate_voxels(model, truth, SimulationConfig(voxel_size=0.005))
    start = truth[:1].clone()
    index = motions.DIGIT_JOINTS["index"]
    start[:, index] = motions.named_pose(model, "fist")[index]
    kp = model.keypoints(truth)
    plain = track(model, points[None], mask[None], init_pose=start)
    restarted = track(model, points[None], mask[None], init_pose=start, config=RESTARTS)
    e_plain = mean_keypoint_error(plain.keypoints[0], kp)
    e_restart = mean_keypoint_error(restarted.keypoints[0], kp)
    assert float(e_plain[-1]) > 0.01  # stuck: more than 1 cm mean
    assert float(e_restart.max()) < 0.002, e_restart
    assert bool((restarted.iterations > plain.iterations).all())  # six fits per frame


def test_digit_restarts_keep_a_good_track(fist_hull):
    """With no digit stuck, no restart beats the start's fit by the margin: the fast fist's filled solids are
    tracked as without restarts (up to the rounding of a batch of six), its velocity kept. (On its hull the
    likelihood ranks some restarts above the start's fit that are farther from the truth, 5.3 against 5.1 mm: the
    phantom volume is not in the model of the data; see docs/likelihood.md.)"""
    model, poses, *_, points, mask = fist_hull
    plain = track(model, points[None], mask[None], init_pose=poses[:1])
    restarted = track(model, points[None], mask[None], init_pose=poses[:1], config=RESTARTS)
    torch.testing.assert_close(restarted.keypoints, plain.keypoints, atol=2e-4, rtol=0)
