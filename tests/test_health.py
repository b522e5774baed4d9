import pytest
import torch

from torchhand.estimate.health import FrameHealth, HealthConfig, HealthMonitor, fit_terms, frame_health
from torchhand.hand import motions
from torchhand.layout import PALM_T

from .conftest import fill_frames


def _frames(model, n=3):
    pose = motions.wave(model, 50)[::10][:n].clone()
    pose[:, PALM_T] += pose.new_tensor([0.2, -0.1, 0.5])
    pts, mask, _ = fill_frames(model, pose, 0.005)
    return pose, pts, mask


def _shifted(pose, dx=0.05):
    off = pose.clone()
    off[:, 0] += dx
    return off


def test_fit_terms_drop_when_the_hand_is_off(model):
    pose, pts, mask = _frames(model)
    llv, out, sup = fit_terms(model, pts, mask, pose)
    assert llv.shape == out.shape == (3,) and sup.shape == (3, 16)
    assert (out < 0.05).all() and (sup > 0.3).all()
    llv2, out2, sup2 = fit_terms(model, pts, mask, _shifted(pose))
    assert (llv2 < llv - 0.25).all() and (out2 > out + 0.05).all()
    assert ((sup2 < 0.3).sum(-1) >= 3).all()


def test_fit_terms_follow_dtype(model32):
    pose, pts, mask = _frames(model32, 2)
    llv, out, sup = fit_terms(model32, pts, mask, pose)
    assert llv.dtype == out.dtype == sup.dtype == torch.float32 and torch.isfinite(llv).all()


def test_frame_health_without_level_is_never_lost(model):
    pose, pts, mask = _frames(model, 2)
    S = 2
    h = frame_health(model, pts, mask, _shifted(pose), torch.ones(S, dtype=torch.bool), torch.zeros(S, 3),
                     torch.zeros(S, dtype=torch.bool))  # fmt: skip
    assert isinstance(h, FrameHealth)
    assert torch.equal(h.score, torch.ones(S, dtype=h.score.dtype)) and not h.lost.any()


def test_monitor_flags_a_lost_frame_and_keeps_its_level(model):
    pose, pts, mask = _frames(model, 3)
    monitor = HealthMonitor(model, 3)
    fitted = torch.ones(3, dtype=torch.bool)
    h = monitor.check(pts, mask, pose, fitted)
    assert not h.lost.any()
    monitor.update(h, ~h.lost)
    level = monitor.level.clone()
    assert torch.allclose(level[:, 0], h.loglik_per_voxel)
    h = monitor.check(pts, mask, pose, fitted)  # the same good fits: at the level
    assert torch.allclose(h.score, torch.ones(3, dtype=h.score.dtype), atol=1e-9) and not h.lost.any()
    bad = pose.clone()
    bad[1] = _shifted(pose[1:2])[0]
    h = monitor.check(pts, mask, bad, fitted)
    assert h.lost.tolist() == [False, True, False] and h.score[1] < 0 and h.deficit[1] > 0.25
    # a frame not fitted is not judged
    h2 = monitor.check(pts, mask, bad, torch.tensor([True, False, True]))
    assert h2.score[1] == 1 and not h2.lost[1] and h2.loglik_per_voxel[1] == 0
    monitor.update(h, ~h.lost)
    assert torch.equal(monitor.level[1], level[1])  # the lost frame left its level alone
    assert torch.allclose(monitor.level[[0, 2]], level[[0, 2]])


@pytest.mark.parametrize(
    "bad", [{"max_deficit": 0}, {"max_outlier": -1.0}, {"window": 0}, {"max_unsupported": float("nan")}]
)
def test_health_config_errors(bad):
    with pytest.raises(ValueError, match="HealthConfig"):
        HealthConfig(**bad)
