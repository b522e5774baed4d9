"""The model of the data, defined once (torchhand.estimate.likelihood): its pieces against hand-written
references, and its callers agreeing on it (the estimator's log-likelihood is mixture_nll's)."""

import math

import pytest
import torch

from torchhand import ECMConfig, HandModel, ecm
from torchhand.estimate.likelihood import (
    OUTLIER_WEIGHT_FLOOR,
    background_log_density,
    estimate_voxel_size,
    initial_log_weights,
    joint_prior_logpdf,
    mixing_weight_floor,
)
from torchhand.estimate.mixture import outlier_log_density
from torchhand.hand import motions
from torchhand.layout import JOINTS, NUM_SEGMENTS
from torchhand.nn import mixture_nll
from torchhand.observe.simulate import SimulationConfig, simulate_voxels


@pytest.fixture(scope="module")
def frames():
    model = HandModel(dtype=torch.float64)
    truth = motions.wave(model, 50)[10:13]
    points, mask, _ = simulate_voxels(model, truth, SimulationConfig(voxel_size=0.005))
    return model, truth, points, mask


def test_background_box_is_the_grown_bounding_box(frames):
    _, _, points, mask = frames
    got = background_log_density(points, mask, "box")
    for b in range(points.shape[0]):
        p = points[b][mask[b]]
        extent = p.amax(0) - p.amin(0) + 0.02
        assert got[b].item() == pytest.approx(-math.log(extent.prod().item()), rel=1e-12)
    assert torch.equal(got, outlier_log_density(points, mask))


def test_background_occupied_is_at_least_the_datas_own_density(frames):
    _, _, points, mask = frames
    v = estimate_voxel_size(points, mask)
    got = background_log_density(points, mask, "occupied")  # voxel size estimated
    n = mask.sum(-1).double()
    expected = torch.maximum(outlier_log_density(points, mask), -torch.log(n * v**3))
    torch.testing.assert_close(got, expected, rtol=0, atol=0)
    assert bool((got > outlier_log_density(points, mask)).all())  # a filled hand: its own density is higher
    given = background_log_density(points, mask, "occupied", voxel_size=0.01)
    torch.testing.assert_close(given, torch.maximum(outlier_log_density(points, mask), -torch.log(n * 1e-6)))
    with pytest.raises(ValueError, match="outlier density"):
        background_log_density(points, mask, "uniform")


def test_mixing_weight_floor_and_initial_weights(frames):
    model = frames[0]
    lw = initial_log_weights(model, 2, True, 0.05)
    assert lw.shape == (2, NUM_SEGMENTS + 1)
    torch.testing.assert_close(lw.exp().sum(-1), torch.ones(2, dtype=lw.dtype))
    share = model.segment_volumes / model.segment_volumes.sum()
    floor = mixing_weight_floor(model, True, 0.05, 0.25)
    torch.testing.assert_close(floor[:NUM_SEGMENTS], 0.25 * 0.95 * share)
    assert floor[-1].item() == OUTLIER_WEIGHT_FLOOR
    torch.testing.assert_close(mixing_weight_floor(model, False, 0.05, 0.5), 0.5 * share)


def test_joint_prior_is_the_weighted_quadratic_of_the_joints():
    g = torch.Generator().manual_seed(0)
    pose, start = torch.randn(4, 27, generator=g, dtype=torch.float64), torch.randn(4, 27, generator=g).double()
    w = torch.rand(4, 21, generator=g, dtype=torch.float64)
    naive = torch.stack([-0.5 * sum(w[b, i] * (pose[b, j] - start[b, j]) ** 2 for i, j in enumerate(range(27)[JOINTS]))
                         for b in range(4)])  # fmt: skip
    torch.testing.assert_close(joint_prior_logpdf(pose, start, w), naive)
    pose[:, :6] += 1.0  # the palm is not part of it
    torch.testing.assert_close(joint_prior_logpdf(pose, start, w), naive)


def test_the_estimators_loglik_is_mixture_nll_of_its_fit(frames):
    """One model: ``-mixture_nll`` at a converged fit, with the fit's own mixing weights, background density and
    voxel size, is the ``ECMInfo.loglik`` the estimator reports (the fixed point of its E-step)."""
    model, truth, points, mask = frames
    v = estimate_voxel_size(points, mask)
    for density in (None, "occupied", "box"):  # None: the default, the diffuse density with the forearm term
        cfg = ECMConfig(outlier_density=density, voxel_size=v, tol=1e-9, step_tol=1e-9, max_iters=200)
        pose, lw, info = ecm(model, points, mask, truth, config=cfg)
        assert bool(info.converged.all()) and info.forearm.shape == (len(truth), 13)
        kw = {} if density is None else {"outlier_density": density}  # mixture_nll's defaults are the fit's
        nll = mixture_nll(model, pose, points, mask, log_weights=lw, voxel_size=v, forearm=info.forearm, **kw)
        torch.testing.assert_close(-nll, info.loglik, rtol=1e-6, atol=1e-4)
        without = mixture_nll(model, pose, points, mask, log_weights=lw, voxel_size=v, **kw)
        assert bool((without != nll).all())  # the forearm term is part of the model
