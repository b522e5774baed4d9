"""The forearm term of the background (issue 20): a Gaussian beyond the wrist, fitted with the pose, explains a
forearm's dense voxels, which otherwise pull the palm towards them."""

import torch

from torchhand.estimate.em import WIDE_BASIN, ECMConfig, ecm
from torchhand.estimate.likelihood import (
    FOREARM_ANCHOR,
    FOREARM_STD_RANGE,
    background_with_forearm,
    forearm_start,
    forearm_update,
)
from torchhand.eval.metrics import mean_keypoint_error
from torchhand.hand.prior import sample
from torchhand.observe.simulate import SimulationConfig, simulate_voxels


def _frames(model, n=4, wrist=True, seed=0):
    poses = sample(model, n, torch.Generator().manual_seed(seed)).to(model.dtype)
    points, mask, labels = simulate_voxels(model, poses, SimulationConfig(voxel_size=0.005, wrist=wrist))
    return poses, points, mask, labels


def _err_mm(model, pose, truth):
    return mean_keypoint_error(model.keypoints(pose), model.keypoints(truth)) * 1e3


def test_a_forearm_no_longer_pulls_the_fit(model32):
    """From the true pose (with WIDE_BASIN, as the refiner fits), the forearm's voxels pulled the palm 13-18 mm
    (median) with every background density; with the forearm term the fit ends within 2 mm, and the background's
    weight is the forearm's share of the voxels."""
    truth, points, mask, labels = _frames(model32)
    share = ((labels == -1) & mask).sum(1) / mask.sum(1)
    with_term, _, info = ecm(model32, points, mask, truth, config=ECMConfig(coarse_to_fine=WIDE_BASIN))
    without, _, _ = ecm(model32, points, mask, truth, config=ECMConfig(coarse_to_fine=WIDE_BASIN, forearm=False))
    e_with, e_without = _err_mm(model32, with_term, truth), _err_mm(model32, without, truth)
    assert float(e_with.max()) < 2.0 and float(e_without.median()) > 5.0, (e_with, e_without)
    assert float((info.weights[:, -1] - share).abs().max()) < 0.05
    assert not bool(info.lost.any())


def test_without_a_forearm_the_term_changes_little(model32):
    """On a hand without a forearm the term explains next to nothing: the fit is the one without it to half a
    millimetre (0.33 mm measured, within the fits' stopping tolerance)."""
    truth, points, mask, _ = _frames(model32, wrist=False, seed=1)
    start = model32.clamp(truth + 0.01)
    a, _, info = ecm(model32, points, mask, start)
    b, _, _ = ecm(model32, points, mask, start, config=ECMConfig(forearm=False))
    assert float((model32.keypoints(a) - model32.keypoints(b)).norm(dim=-1).max()) < 5e-4
    assert float(info.forearm[:, 12].exp().max()) < 1.0  # its share of a background of 0.001


def test_the_term_stays_beyond_the_wrist(model64):
    """Whatever the voxels it is given, the forearm's centre stays :data:`FOREARM_ANCHOR` beyond the wrist along
    the palm's axis and its standard deviations within :data:`FOREARM_STD_RANGE`: it never becomes a part of the
    hand."""
    truth, points, mask, labels = _frames(model64, n=2, wrist=False)
    f0 = forearm_start(model64, truth)
    st = model64.state(truth)
    wrist, palm_y = st.keypoints[:, 0], st.T_world_segment[:, 0, :3, 1]
    # the palm's own voxels, all given to the forearm
    resp = ((labels == 0) & mask).to(points.dtype)
    f = forearm_update(points, resp, resp, wrist, palm_y, f0)
    beyond = ((f[:, :3] - wrist) * -palm_y).sum(-1)
    assert bool((beyond >= FOREARM_ANCHOR - 1e-9).all())
    std = torch.linalg.eigvalsh(f[:, 3:12].reshape(-1, 3, 3)).sqrt()
    assert bool((std >= FOREARM_STD_RANGE[0] - 1e-9).all() and (std <= FOREARM_STD_RANGE[1] + 1e-9).all())
    # no voxels for it: the mean and covariance are kept
    kept = forearm_update(points, resp * 0, resp, wrist, palm_y, f0)
    torch.testing.assert_close(kept[:, :12], f0[:, :12])


def test_background_with_forearm_is_the_mixture(model64):
    """The background with the term is ``(1 - a) u + a N(x; m, S)`` at every voxel, and the forearm's share is its
    part of it (a naive evaluation in float64)."""
    truth, points, mask, _ = _frames(model64, n=2)
    f = forearm_start(model64, truth)
    u = torch.tensor([-5.0, -6.0], dtype=torch.float64)
    total, share = background_with_forearm(points, u, f)
    m, S, a = f[:, :3], f[:, 3:12].reshape(-1, 3, 3), f[:, 12].exp()
    gauss = torch.distributions.MultivariateNormal(m[:, None], S[:, None]).log_prob(points).exp()
    naive = (1 - a)[:, None] * u.exp()[:, None] + a[:, None] * gauss
    torch.testing.assert_close(total.exp(), naive)
    torch.testing.assert_close(share, a[:, None] * gauss / naive)
