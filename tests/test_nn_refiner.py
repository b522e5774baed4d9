"""HandRefiner: refinement from rough starts, batching, the backward modes, the prior option, bad input."""

import pytest
import torch

from torchhand.errors import DTypeError, ShapeError, TorchhandError
from torchhand.hand.prior import PosePrior
from torchhand.layout import JOINTS
from torchhand.nn.memory import saved_tensor_bytes
from torchhand.nn.refiner import HandRefiner, refiner_config

from .conftest import fill_frames, random_poses


def _near(model, truth):
    """A warm start: 0.02 rad on every angle, 3 mm on each palm coordinate."""
    start = truth + 0.02
    start[:, :3] = truth[:, :3] + 0.003
    return model.clamp(start)


def _kp_err(model, a, b):
    return (model.keypoints(a) - model.keypoints(b)).norm(dim=-1).mean(-1)


@pytest.fixture(scope="module")
def frames(model32):
    truth = random_poses(model32, 2, seed=4, rot=0.5, trans=0.02)
    points, mask, _ = fill_frames(model32, truth, 0.006)
    return truth, points, mask


def test_refines_rough_starts_and_records_no_graph_by_default(model32, frames):
    truth, points, mask = frames
    rough = truth + 0.05  # 0.05 rad on every angle, 2 cm on each palm coordinate
    rough[:, :3] = truth[:, :3] + 0.02
    rough = model32.clamp(rough)
    refiner = HandRefiner(model32)
    assert refiner.config.coarse_to_fine and refiner.backward == "none"
    x0 = rough.clone().requires_grad_()
    r = refiner(points.clone().requires_grad_(), mask, init_pose=x0)
    assert r.converged.all()
    assert _kp_err(model32, r.pose, truth).max() < 2e-3
    assert r.pose.shape == (2, 27) and r.keypoints.shape == (2, 21, 3) and r.loglik.shape == (2,)
    assert not r.pose.requires_grad and not r.keypoints.requires_grad and r.pose.grad_fn is None
    torch.testing.assert_close(r.keypoints, model32.keypoints(r.pose))
    assert (r.loglik < 0).all() or (r.loglik > 0).all()  # a log-density sum, finite
    assert torch.isfinite(r.loglik).all() and (r.iterations > 0).all()


def test_leading_dims_and_keypoint_start(model32, frames):
    truth, points, mask = frames
    refiner = HandRefiner(model32, config=refiner_config(coarse_to_fine=()))
    start = _near(model32, truth)
    flat = refiner(points, mask, init_pose=start)
    assert flat.converged.all() and _kp_err(model32, flat.pose, truth).max() < 2e-3
    nested = refiner(points[:, None], mask[:, None], init_pose=start[:, None])
    assert nested.pose.shape == (2, 1, 27) and nested.converged.shape == (2, 1)
    torch.testing.assert_close(nested.pose[:, 0], flat.pose)
    from_kp = refiner(points, mask, init_keypoints=model32.keypoints(start))
    assert from_kp.converged.all() and _kp_err(model32, from_kp.pose, truth).max() < 2e-3


def test_unroll_mode_gradients_and_graph_memory_grows_with_k(model32, frames):
    truth, points, mask = frames
    cfg = refiner_config(coarse_to_fine=())
    sizes = {}
    for k in (1, 3):
        x0 = _near(model32, truth).requires_grad_()
        p = points.clone().requires_grad_()
        r, sizes[k] = saved_tensor_bytes(
            lambda: HandRefiner(model32, backward="unroll", config=cfg, unroll_steps=k)(p, mask, init_pose=x0)  # noqa: B023
        )
        gp, gx = torch.autograd.grad(r.keypoints.sum(), (p, x0))
        assert torch.isfinite(gp).all() and torch.isfinite(gx).all() and gx[:, JOINTS].abs().sum() > 0
        assert r.converged.all() and _kp_err(model32, r.pose, truth).max() < 2e-3
    assert 2.5 * sizes[1] < sizes[3] < 3.5 * sizes[1]
    _, none_bytes = saved_tensor_bytes(lambda: HandRefiner(model32, config=cfg)(p, mask, init_pose=x0))
    assert none_bytes == 0


def test_prior_option_polishes_with_the_pose_prior(model32):
    prior = PosePrior(model32)
    truth = prior.sample(2, generator=torch.Generator().manual_seed(0), orientation="fixed")
    points, mask, _ = fill_frames(model32, truth, 0.006)
    cfg = refiner_config(coarse_to_fine=())
    start = _near(model32, truth)
    plain = HandRefiner(model32, config=cfg, polish_iters=8)(points, mask, init_pose=start)
    with_prior = HandRefiner(model32, config=cfg, prior=prior, polish_iters=8)(points, mask, init_pose=start)
    assert with_prior.converged.all() and plain.converged.all()
    assert (prior.energy(with_prior.pose) < prior.energy(plain.pose)).all()  # pulled towards likelier poses
    assert _kp_err(model32, with_prior.pose, truth).max() < 3e-3  # measured 1.6 and 2.2 mm (the prior pulls)


def test_lost_says_the_fit_is_not_where_the_voxels_are(model32, frames):
    """Started 1 m from the voxels the refiner leaves the hand where it was and may well report ``converged``;
    ``lost`` (quality near 0) says the fit is wrong, where from the truth it is not (quality high). The same from
    a polished pose (quality judged where the Newton steps end) and batched with leading dims."""
    truth, points, mask = frames
    far = truth.clone()
    far[:, :3] += 1.0
    start = torch.stack([truth, far], 1)  # (2, 2, 27): per frame, the truth then 1 m away
    pts, m = points[:, None].expand(-1, 2, -1, -1), mask[:, None].expand(-1, 2, -1)
    for polish in (0, 2):
        r = HandRefiner(model32, polish_iters=polish)(pts, m, init_pose=start)
        assert r.quality.shape == r.lost.shape == (2, 2) and r.lost.dtype == torch.bool
        assert r.lost.tolist() == [[False, True], [False, True]], polish
        assert (r.quality[:, 0] > 0.6).all() and (r.quality[:, 1] < 0.05).all(), r.quality
        if polish == 0:
            torch.testing.assert_close(r.quality.reshape(-1), r.info.quality)
        else:  # a few Newton steps from the converged fit: about the ECM fit's quality
            assert (r.quality[:, 0] - r.info.quality.reshape(2, 2)[:, 0]).abs().max() < 0.05


def test_module_moves_and_holds_the_model(frames):
    refiner = HandRefiner().to(torch.float64)
    assert refiner.model.dtype == torch.float64
    truth, points, mask = frames
    refiner.config = refiner_config(coarse_to_fine=())
    r = refiner(points.double(), mask, init_pose=truth.double())
    assert r.pose.dtype == torch.float64


def test_empty_frame_keeps_its_start(model32, frames):
    truth, points, mask = frames
    m = mask.clone()
    m[1] = False
    start = _near(model32, truth)
    r = HandRefiner(model32, backward="implicit", config=refiner_config(coarse_to_fine=()))(points, m, init_pose=start)
    assert not r.converged[1] and r.info.empty[1] and r.loglik[1] == 0
    assert r.quality[1] == 0 and not r.lost[1] and not r.lost[0]  # not fitted: no quality, and not lost
    torch.testing.assert_close(r.pose[1], start[1])
    assert r.converged[0]


def test_bad_input(model32, frames):
    truth, points, mask = frames
    refiner = HandRefiner(model32)
    with pytest.raises(TorchhandError, match="exactly one"):
        refiner(points, mask)
    with pytest.raises(TorchhandError, match="exactly one"):
        refiner(points, mask, init_pose=truth, init_keypoints=model32.keypoints(truth))
    with pytest.raises(ShapeError, match="init_pose"):
        refiner(points, mask, init_pose=truth[:1])
    with pytest.raises(ShapeError, match="mask"):
        refiner(points, mask[:, :3], init_pose=truth)
    with pytest.raises(DTypeError, match="float32 like the model"):
        refiner(points.double(), mask, init_pose=truth)
    with pytest.raises(TorchhandError, match="backward"):
        HandRefiner(model32, backward="adjoint")
    with pytest.raises(TorchhandError, match="hessian"):
        HandRefiner(model32, hessian="bfgs")
    with pytest.raises(TorchhandError, match="unroll_steps"):
        HandRefiner(model32, unroll_steps=0)
    with pytest.raises(TorchhandError, match="HandModel"):
        HandRefiner("hand")
