import pytest
import torch

import torchhand.estimate.em as ecm_module
from torchhand.errors import ShapeError
from torchhand.estimate.em import WIDE_BASIN, ECMConfig, ecm
from torchhand.estimate.likelihood import estimate_voxel_size
from torchhand.hand.model import HandModel
from torchhand.layout import JOINTS, NUM_COMPONENTS, NUM_JOINTS, NUM_SEGMENTS, PALM_T
from torchhand.observe import voxels
from torchhand.solver import SOLVER_DAMPING, lm_update

from .conftest import fill_frames, random_poses


def _kp_err(model, a, b):
    return (model.keypoints(a) - model.keypoints(b)).norm(dim=-1).mean(-1)


@pytest.mark.parametrize("method", ["exact", "paper"])
def test_recovers_perturbed_pose(model, method):
    truth = random_poses(model, 3, seed=21, rot=0.5, trans=0.05)
    truth = model.clamp(truth)
    pts, mask, _ = fill_frames(model, truth)
    g = torch.Generator().manual_seed(0)
    init = truth.clone()
    init[:, JOINTS] += 0.15 * torch.randn(3, NUM_JOINTS, generator=g, dtype=torch.float64)
    init[:, PALM_T] += 0.005 * torch.randn(3, 3, generator=g, dtype=torch.float64)
    init = model.clamp(init)
    # the paper's M-step in the paper's own setting: no outlier component
    est, lw, info = ecm(model, pts, mask, init, config=ECMConfig(method=method, outliers=method == "exact"))
    assert (_kp_err(model, est, truth) < _kp_err(model, init, truth)).all()
    assert (_kp_err(model, est, truth) < (0.002 if method == "exact" else 0.004)).all()
    assert torch.allclose(info.weights.sum(-1), torch.ones(3, dtype=torch.float64))
    assert info.weights.shape == (3, NUM_COMPONENTS if method == "exact" else NUM_SEGMENTS)
    assert info.iterations.min() >= 1


def test_exact_never_lowers_the_log_posterior(model, monkeypatch):
    """The exact loop accepts a trial on the observed-data log-posterior (log-likelihood plus joint prior), the
    negated cost of its Levenberg-Marquardt state: recorded at every iteration, the accepted value never falls,
    an accepted trial's value is the trial's, and a trial that would lower it is rejected."""
    truth = model.clamp(random_poses(model, 4, seed=3, rot=0.3, trans=0.02))
    pts, mask, _ = fill_frames(model, truth)
    g = torch.Generator().manual_seed(0)
    init = truth.clone()
    init[:, JOINTS] += 0.3 * torch.randn(4, NUM_JOINTS, generator=g, dtype=torch.float64)
    init = model.clamp(init)
    trace = []

    def recording_update(state, x, cost, residual, jacobian, policy):
        new, accept = lm_update(state, x, cost, residual, jacobian, policy)
        trace.append((-cost, -state.cost, -new.cost, accept))
        return new, accept

    monkeypatch.setattr(ecm_module, "lm_update", recording_update)
    # no tolerances and no compaction: every frame iterates in place; the strong over-relaxation makes some
    # trials overshoot
    config = ECMConfig(max_iters=30, tol=0.0, step_tol=0.0, compact_fraction=0.0, relaxation=1.9)
    ecm(model, pts, mask, init, config=config)
    trial, before, after, accept = (torch.stack(t) for t in zip(*trace))  # each (iterations, B)
    assert accept[0].all() and not accept.all()  # the start is accepted, some trials are not
    assert (after[1:] >= after[:-1]).all()
    assert torch.equal(after[accept], trial[accept]) and torch.equal(after[~accept], before[~accept])
    assert not accept[trial < before].any()


def test_batched_equals_singles(model):
    truth = model.clamp(random_poses(model, 3, seed=5, rot=0.3, trans=0.02))
    pts, mask, _ = fill_frames(model, truth)
    init = model.clamp(truth + 0.05)
    est, _, info = ecm(model, pts, mask, init)
    for i in range(3):
        n = int(mask[i].sum())
        e1, _, i1 = ecm(model, pts[i : i + 1, :n], mask[i : i + 1, :n], init[i : i + 1])
        assert torch.allclose(e1[0], est[i], atol=1e-6)
        assert i1.iterations[0] == info.iterations[i]


def test_empty_frame_and_hidden_segment(model):
    truth = model.clamp(random_poses(model, 2, seed=8, rot=0.3, trans=0.02))
    pts, mask, labels = fill_frames(model, truth)
    mask[0] = False  # frame 0 is empty
    mask[1] &= labels[1] != 6  # frame 1 has no voxels of the index distal segment
    init = model.clamp(truth + 0.02)
    for density in ("occupied", "box"):
        est, lw, info = ecm(model, pts, mask, init, config=ECMConfig(outlier_density=density))
        assert torch.isfinite(est).all() and torch.isfinite(lw).all()
        assert info.empty.tolist() == [True, False] and not info.converged[0]
        assert torch.equal(est[0], init[0])
        assert ((est[:, JOINTS] >= model.lower[JOINTS]) & (est[:, JOINTS] <= model.upper[JOINTS])).all()
    # with the bounding-box outlier density the hidden segment stays near where the prior puts it (the robust
    # occupied-volume density lets its neighbours take over its place: see ECMConfig.outlier_density)
    assert (model.keypoints(est[1])[8] - model.keypoints(truth[1])[8]).norm() < 0.01


def test_outlier_component_helps():
    model = HandModel(dtype=torch.float64)
    truth = model.clamp(random_poses(model, 2, seed=13, rot=0.3, trans=0.02))
    pts, mask, labels = fill_frames(model, truth)
    g = torch.Generator().manual_seed(1)
    pts, mask, labels = voxels.add_outliers(pts, mask, labels, 0.15, generator=g)
    errs = {}
    for outliers in (True, False):
        est, _, _ = ecm(model, pts, mask, truth, config=ECMConfig(outliers=outliers))
        errs[outliers] = _kp_err(model, est, truth).mean()
    assert errs[True] < errs[False]


def test_bad_input(model):
    with pytest.raises(ShapeError):
        ecm(model, torch.zeros(2, 10, 2, dtype=torch.float64), torch.ones(2, 10, dtype=torch.bool), model.rest_pose(2))
    with pytest.raises(ShapeError):
        ecm(model, torch.zeros(2, 10, 3, dtype=torch.float64), torch.ones(2, 9, dtype=torch.bool), model.rest_pose(2))
    with pytest.raises(ShapeError):
        ecm(model, torch.zeros(2, 10, 3, dtype=torch.float64), torch.ones(2, 10, dtype=torch.bool), model.rest_pose(3))
    with pytest.raises(ValueError):
        ECMConfig(method="magic")


def test_wide_basin_converges_from_far_starts(model):
    """From joint angles 0.5 rad (one sigma) off, the coarse-to-fine stages (WIDE_BASIN) find every frame
    where a single stage of the diffuse density loses some."""
    truth = model.clamp(random_poses(model, 8, seed=21, rot=0.5, trans=0.05))
    pts, mask, _ = fill_frames(model, truth)
    g = torch.Generator().manual_seed(0)
    init = truth.clone()
    init[:, JOINTS] += 0.5 * torch.randn(8, NUM_JOINTS, generator=g, dtype=torch.float64)
    init[:, PALM_T] += 0.01 * torch.randn(8, 3, generator=g, dtype=torch.float64)
    init = model.clamp(init)
    plain, _, info_plain = ecm(model, pts, mask, init, config=ECMConfig(box_start=False))
    boxed, _, _ = ecm(model, pts, mask, init)
    wide, _, info_wide = ecm(model, pts, mask, init, config=ECMConfig(coarse_to_fine=WIDE_BASIN))
    assert (_kp_err(model, wide, truth) < 0.002).all()
    assert (_kp_err(model, plain, truth) > 0.004).sum() >= 2
    # the default's box stage before the diffuse one widens the basin too (0.6-2.3 mm here)
    assert (_kp_err(model, boxed, truth) < 0.004).all()
    # every stage iterates at least once, and the iterations of the stages add up
    assert (info_wide.iterations >= len(WIDE_BASIN) + 1).all()
    assert info_wide.converged.all()


def test_exact_loop_damping_changes_little(model):
    """The exact loop's fit hardly depends on its damping range (see torchhand.solver.ECM_DAMPING): with the
    solver's policy it lands within a micrometre of the same poses."""
    truth = model.clamp(random_poses(model, 3, seed=21, rot=0.5, trans=0.05))
    pts, mask, _ = fill_frames(model, truth)
    g = torch.Generator().manual_seed(0)
    init = truth.clone()
    init[:, JOINTS] += 0.15 * torch.randn(3, NUM_JOINTS, generator=g, dtype=torch.float64)
    init = model.clamp(init)
    est, _, info = ecm(model, pts, mask, init)
    est_s, _, info_s = ecm(model, pts, mask, init, config=ECMConfig(damping=SOLVER_DAMPING))
    assert info.converged.all() and info_s.converged.all()
    assert (model.keypoints(est) - model.keypoints(est_s)).norm(dim=-1).max() < 1e-6


@pytest.mark.parametrize("density", ["occupied", "box"])
def test_outlier_cap_bounds_the_outlier_weight(model, density):
    truth = model.clamp(random_poses(model, 2, seed=13, rot=0.3, trans=0.02))
    pts, mask, labels = fill_frames(model, truth)
    g = torch.Generator().manual_seed(1)
    pts, mask, labels = voxels.add_outliers(pts, mask, labels, 0.5, generator=g)
    _, _, free = ecm(model, pts, mask, truth, config=ECMConfig(outlier_density=density))
    assert (free.weights[:, -1] > 0.2).all()  # without a cap, the clutter takes a large weight
    for cap in (0.2, 0.05):
        _, lw, info = ecm(model, pts, mask, truth, config=ECMConfig(outlier_density=density, outlier_cap=cap))
        assert (info.weights[:, -1] <= cap * (1 + 1e-12)).all()
        assert torch.allclose(info.weights.sum(-1), torch.ones(2, dtype=torch.float64))


def test_estimate_voxel_size_known_spacing():
    spacing = 0.004
    axis = torch.arange(6, dtype=torch.float64) * spacing
    grid = torch.cartesian_prod(axis, axis, axis)  # (216, 3)
    g = torch.Generator().manual_seed(0)
    grid = grid[torch.randperm(len(grid), generator=g)] + torch.tensor([0.1, -0.2, 0.3], dtype=torch.float64)
    points = torch.zeros(3, 250, 3, dtype=torch.float64)
    mask = torch.zeros(3, 250, dtype=torch.bool)
    points[0, :216], mask[0, :216] = grid, True  # frame 0: the grid, then padding (at the origin)
    points[1, 30 : 30 + 108], mask[1, 30 : 30 + 108] = 2 * grid[:108], True  # frame 1: twice the spacing, padded first
    # frame 2: empty
    v = estimate_voxel_size(points, mask)
    assert v.shape == (3,)
    assert torch.allclose(v[:2], torch.tensor([spacing, 2 * spacing], dtype=torch.float64), rtol=1e-9)
    assert v[2] == 0.003
    # a single voxel has no neighbour, and no voxels at all give the default too
    one = estimate_voxel_size(grid[None, :1], torch.ones(1, 1, dtype=torch.bool))
    none = estimate_voxel_size(torch.zeros(2, 0, 3, dtype=torch.float64), torch.zeros(2, 0, dtype=torch.bool))
    assert one.tolist() == [0.003] and none.tolist() == [0.003, 0.003]


def test_ecm_records_no_graph_whatever_the_inputs(model):
    """Issue 11: ecm recorded all its iterations when inputs required grad; it runs under no_grad now, with
    the same result."""
    truth = random_poses(model, 2, seed=3)
    points, mask, _ = fill_frames(model, truth, 0.006)
    start = model.clamp(truth + 0.02)
    ref = ecm(model, points, mask, start, config=ECMConfig(max_iters=5))
    p, lw, info = ecm(
        model, points.clone().requires_grad_(), mask, start.clone().requires_grad_(), config=ECMConfig(max_iters=5)
    )
    assert not p.requires_grad and not lw.requires_grad and p.grad_fn is None
    assert torch.equal(p, ref[0]) and torch.equal(lw, ref[1]) and torch.equal(info.loglik, ref[2].loglik)
