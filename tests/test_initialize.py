import pytest
import torch

from torchhand import so3
from torchhand.errors import DTypeError, ModelError, ShapeError
from torchhand.estimate.em import ecm
from torchhand.estimate.initialization import (
    HYPOTHESIS_KINDS,
    InitConfig,
    hypotheses,
    initialize,
    mirror_model,
    score_hypotheses,
)
from torchhand.hand.model import HandModel
from torchhand.hand.prior import PosePrior
from torchhand.hand.shape import HandShape
from torchhand.layout import NUM_PARAMS, PALM_R

from .conftest import fill_frames

#: a small multi-start: two modes, the principal axes and a few uniform rotations
TINY = InitConfig(modes=("open", "fist"), spread_deg=(), uniform=4, screen_keep=12, keep=3, finalists=1)


def _truth(model, n=2, seed=0):
    """Prior poses, uniform orientation, palm near (0.1, 0, 0.3)."""
    g = torch.Generator().manual_seed(seed)
    pose = PosePrior(model).sample(n, g, translation=[0.1, 0.0, 0.3])
    return pose


def _err_mm(model, a, b):
    return (model.keypoints(a) - model.keypoints(b)).norm(dim=-1).mean(-1) * 1e3


def test_hypotheses_shapes_and_kinds(model):
    truth = _truth(model)
    pts, mask, _ = fill_frames(model, truth)
    cfg = InitConfig(modes=("open", "pinch"), spread_deg=(30.0,), uniform=5)
    starts, kinds, modes = hypotheses(model, pts, mask, cfg)
    per_mode = 24 + 24 + 5
    assert starts.shape == (2, 2 * per_mode, NUM_PARAMS)
    assert kinds.shape == modes.shape == (2 * per_mode,)
    assert [HYPOTHESIS_KINDS[int(k)] for k in kinds[:per_mode]].count("principal") == 4
    # every start puts the mixture's mean on the voxels' centroid, and lies within the limits
    assert torch.equal(model.clamp(starts), starts)
    c = (pts * mask[..., None]).sum(1) / mask.sum(1, keepdim=True)
    means, _ = model.gaussians(starts)
    w = model.segment_volumes / model.segment_volumes.sum()
    mu = (w[:, None] * means).sum(-2)
    assert torch.allclose(mu, c[:, None].expand_as(mu), atol=1e-9)
    # the 24 signed permutations of one mode are distinct rotations
    R = so3.exp(starts[0, :24, PALM_R])
    d = (R[:, None] - R[None]).flatten(2).norm(dim=-1) + torch.eye(24, dtype=R.dtype) * 10
    assert d.min() > 0.5


def test_score_prefers_the_truth(model):
    truth = _truth(model, 3)
    pts, mask, _ = fill_frames(model, truth)
    wrong = truth.clone()
    wrong[:, PALM_R] = so3.compose_local(truth[:, PALM_R], truth.new_tensor([[0.0, 0.0, 2.0]]).expand(3, 3))
    s = score_hypotheses(model, pts, mask, torch.stack([truth, wrong], 1), 1e-4)
    assert s.shape == (3, 2)
    assert (s[:, 0] > s[:, 1]).all()


def test_initialize_recovers_from_a_wrong_start(model):
    truth = _truth(model, 2, seed=1)
    pts, mask, _ = fill_frames(model, truth)
    wrong = truth.clone()  # the palm turned by 150 degrees: plain ECM from here does not come back
    wrong[:, PALM_R] = so3.compose_local(truth[:, PALM_R], truth.new_tensor([[2.6, 0.0, 0.0]]).expand(2, 3))
    plain, _, _ = ecm(model, pts, mask, wrong)
    assert (_err_mm(model, plain, truth) > 10).all()
    pose, score, info = initialize(model, pts, mask, TINY, extra=wrong[:, None])
    assert (_err_mm(model, pose, truth) < 5).all()
    assert torch.isfinite(score).all()
    assert info.kinds[-1] == HYPOTHESIS_KINDS.index("extra")
    # the winner scores best among the refined ones, and the table says so
    assert torch.equal(score, info.refined_scores.amax(1))
    rows = info.table(0)
    assert len(rows) == info.starts.shape[1]
    assert sum(r["winner"] for r in rows) == 1
    assert sum(r["refined_score"] is not None for r in rows) == info.kept.shape[1]


def test_initialize_float32_shapes_and_dtype(device):
    model32 = HandModel().to(device)
    truth = _truth(model32, 3, seed=2)
    pts, mask, _ = fill_frames(model32, truth)
    mask[2] = False  # a frame without voxels: a finite pose, score 0, flagged empty
    pose, score, info = initialize(model32, pts, mask, TINY)
    assert pose.shape == (3, NUM_PARAMS) and score.shape == (3,)
    assert pose.dtype == score.dtype == torch.float32 and pose.device == pts.device == score.device
    assert not pose.requires_grad
    assert info.side == ["right"] * 3
    assert info.starts.shape[:2] == (3, info.kinds.shape[0])
    assert torch.equal(model32.clamp(pose), pose)
    assert (_err_mm(model32, pose[:2], truth[:2]) < 10).all()
    assert torch.isfinite(pose).all() and score[2] == 0 and bool(info.ecm.empty[2])


def test_initialize_side_auto(model):
    left = mirror_model(model)
    assert left.side == "left"
    truth = _truth(left, 2, seed=3)
    pts, mask, _ = fill_frames(left, truth)
    pose, _, info = initialize(model, pts, mask, TINY, side="auto", other=left)
    assert info.side == ["left", "left"]
    assert set(info.side_scores) == {"right", "left"}
    assert (info.side_scores["left"] > info.side_scores["right"]).all()
    assert (_err_mm(left, pose, truth) < 5).all()


def test_initialize_errors(model, model32):
    truth = _truth(model, 1)
    pts, mask, _ = fill_frames(model, truth)
    with pytest.raises(ShapeError, match="points"):
        initialize(model, pts[0], mask[0])
    with pytest.raises(DTypeError, match="points"):
        initialize(model32, pts, mask)
    with pytest.raises(ValueError, match="side"):
        initialize(model, pts, mask, side="both")
    with pytest.raises(ShapeError, match="extra"):
        initialize(model, pts, mask, extra=truth)
    with pytest.raises(ShapeError, match="extra"):
        initialize(model, pts, mask, extra=truth[None].expand(2, 1, -1))
    for bad in ({"keep": 0}, {"modes": ("wave",)}, {"uniform": -1}, {"prior_weight": -1.0}):
        with pytest.raises(ValueError):
            InitConfig(**bad)
    with pytest.raises(ModelError, match="default hand"):
        mirror_model(HandModel.from_shape(HandShape().scaled(1.1), dtype=torch.float64))
