"""HandModel as a real torch module: the plain-tensor chain, the hand in the state_dict, a learnable shape."""

import pytest
import torch
from torch import nn
from torch.func import functional_call

from torchhand.errors import DTypeError, ModelError
from torchhand.hand.kinematics import chain_transforms
from torchhand.hand.model import HandModel
from torchhand.hand.shape import HandShape, shape_geometry
from torchhand.layout import JOINTS

from .conftest import random_poses

# ---------------------------------------------------------------------------------------------------- the chain


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["f32", "f64"])
def test_native_chain_is_bit_identical_to_pytorch_kinematics(dtype):
    """The plain-tensor chain runs pytorch-kinematics' operations in its order: the same bits, any batch size."""
    m = HandModel(dtype=dtype)
    pk_model = HandModel(dtype=dtype, backend="pk")
    for B in (1, 7, 130):
        p = random_poses(m, B, seed=B)
        native = m.chain.forward(p[:, JOINTS], backend="native")
        ref = m.chain.forward(p[:, JOINTS])  # pytorch-kinematics' forward_kinematics_tensor
        assert native.shape == (B, m.chain.num_frames, 4, 4)
        assert torch.equal(native, ref)
        assert torch.equal(m.keypoints(p), pk_model.keypoints(p))
        assert all(torch.equal(a, b) for a, b in zip(m.gaussians(p), pk_model.gaussians(p)))
    left, left_pk = HandModel(side="left", dtype=dtype), HandModel(side="left", dtype=dtype, backend="pk")
    p = random_poses(m, 7, seed=3)
    assert torch.equal(left.keypoints(p), left_pk.keypoints(p))


def test_native_chain_backward_matches_pytorch_kinematics(model64):
    p = random_poses(model64, 3, seed=2)
    th = p[:, JOINTS].clone().requires_grad_(True)
    w = torch.randn(3, model64.chain.num_frames, 4, 4, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    (g_native,) = torch.autograd.grad((model64.chain.forward(th, backend="native") * w).sum(), th)
    (g_pk,) = torch.autograd.grad((model64.chain.forward(th, backend="pk") * w).sum(), th)
    torch.testing.assert_close(g_native, g_pk, rtol=1e-10, atol=1e-12)


def test_chain_transforms_any_frame_numbering(model64):
    """Frames numbered level by level take the block path; any other numbering the general one: the same bits."""
    c = model64.chain
    th = random_poses(model64, 5, seed=1)[:, JOINTS]
    shuffled = c.levels[:1] + tuple(tuple(reversed(level)) for level in c.levels[1:])
    args = (c.axes, c.offsets, c.is_revolute, c.frame_joint, c.parent)
    assert torch.equal(chain_transforms(th, *args, shuffled), chain_transforms(th, *args, c.levels))


def test_backend_is_checked():
    with pytest.raises(ModelError, match="backend"):
        HandModel(backend="fast")
    with pytest.raises(ModelError, match="backend"):
        HandModel().chain.forward(torch.zeros(1, 21), backend="fast")


# ---------------------------------------------------------------------------------------------------- shape tensors


@pytest.mark.parametrize("side", ["right", "left"])
def test_shape_geometry_matches_the_urdf(side):
    """The differentiable geometry of a shape vector is the URDF's (up to the URDF text's 6-digit rounding)."""
    g = torch.Generator().manual_seed(1)
    for shape in (HandShape(), HandShape().scaled(1.2)):
        v = shape.to_vector()
        v = v * (1 + 0.05 * torch.randn(v.shape, generator=g, dtype=torch.float64))  # an uneven hand
        shape = HandShape.from_vector(v)
        fixed = HandModel.from_shape(shape, side=side, dtype=torch.float64)
        learn = HandModel.from_shape(shape, side=side, dtype=torch.float64, learnable_shape=True)
        for name in ("chain_offsets", "segment_means_local", "cylinder_ends_local", "cylinder_radius"):
            torch.testing.assert_close(getattr(learn, name), getattr(fixed, name), rtol=0, atol=2e-7, msg=name)
        torch.testing.assert_close(learn.segment_volumes, fixed.segment_volumes, rtol=2e-5, atol=0)
        torch.testing.assert_close(
            learn.segment_covariances_local, fixed.segment_covariances_local, rtol=1e-5, atol=1e-11
        )
        torch.testing.assert_close(learn.segment_variances, fixed.segment_variances, rtol=1e-5, atol=1e-12)
        p = random_poses(fixed, 4, seed=5)
        torch.testing.assert_close(learn.keypoints(p), fixed.keypoints(p), rtol=0, atol=5e-7)
    offsets, cylinders = shape_geometry(HandShape().to_vector(), side)
    assert len(cylinders) == 19 and "thumb_cmc" in offsets
    with pytest.raises(ModelError, match="side"):
        shape_geometry(HandShape().to_vector(), "middle")


# ---------------------------------------------------------------------------------------------------- state_dict

_HAND_KEYS = {"chain_offsets", "segment_volumes", "segment_means_local", "segment_covariances_local",
              "cylinder_ends_local", "cylinder_radius", "axes", "lower", "upper", "_extra_state"}  # fmt: skip


def test_state_dict_carries_the_hand(tmp_path):
    """A 1.2x hand's state_dict, saved and loaded with weights_only=True, makes the default model that hand."""
    big = HandModel.from_shape(HandShape().scaled(1.2))
    sd = big.state_dict()
    assert set(sd) == _HAND_KEYS | {"shape_vector"}
    torch.save(sd, tmp_path / "hand.pt")
    loaded = torch.load(tmp_path / "hand.pt", weights_only=True)
    m = HandModel()
    p = random_poses(m, 6, seed=1)
    before = m.keypoints(p)
    assert (before - big.keypoints(p)).abs().max() > 1e-3  # the hands differ by millimetres
    m.load_state_dict(loaded)
    assert torch.equal(m.keypoints(p), big.keypoints(p))
    assert all(torch.equal(a, b) for a, b in zip(m.gaussians(p), big.gaussians(p)))
    assert all(torch.equal(a, b) for a, b in zip(m.cylinders(p), big.cylinders(p)))
    for name, buf in big.named_buffers():  # the derived ones too (principal axes, chain)
        assert torch.equal(dict(m.named_buffers())[name], buf), name
    assert m.description.name == big.description.name and m.urdf == big.urdf
    assert m.hand_shape().same_shape(big.hand_shape())
    # a float32 state_dict carries float32 values: in float64 the hand is the 1.2x hand to float32 rounding
    k64 = m.to(torch.float64).keypoints(p.double()) - HandModel.from_shape(
        HandShape().scaled(1.2), dtype=torch.float64
    ).keypoints(p.double())
    assert k64.abs().max() < 1e-6
    back = HandModel(backend="pk")
    back.load_state_dict(loaded)  # the pytorch-kinematics chain follows as well
    assert torch.equal(back.keypoints(p), big.keypoints(p))


def test_state_dict_of_a_module_that_holds_the_hand():
    net = nn.ModuleDict({"hand": HandModel(), "head": nn.Linear(3, 27)})
    other = nn.ModuleDict({"hand": HandModel.from_shape(HandShape().scaled(0.9)), "head": nn.Linear(3, 27)})
    net.load_state_dict(other.state_dict())
    p = random_poses(net["hand"], 2)
    assert torch.equal(net["hand"].keypoints(p), other["hand"].keypoints(p))
    net.load_state_dict({k: v for k, v in other.state_dict().items() if k.startswith("head.")}, strict=False)


def test_float64_state_dict_keeps_its_precision():
    src = HandModel.from_shape(HandShape().scaled(1.1), dtype=torch.float64)
    m = HandModel()  # float32
    m.load_state_dict(src.state_dict())
    m = m.to(torch.float64)
    p = random_poses(src, 3)
    assert torch.equal(m.keypoints(p), src.keypoints(p))


def test_mismatched_state_dict_raises():
    m = HandModel()
    sd = m.state_dict()
    with pytest.raises(ModelError, match="right hand, this model is a left hand"):
        HandModel(side="left").load_state_dict(sd)
    bad = dict(sd, segment_means_local=torch.zeros(15, 3))
    with pytest.raises(ModelError, match=r"segment_means_local: expected shape \(16, 3\), got \(15, 3\)"):
        m.load_state_dict(bad)
    with pytest.raises(ModelError, match=r"lacks \['chain_offsets'\]"):
        m.load_state_dict({k: v for k, v in sd.items() if k != "chain_offsets"})
    with pytest.raises(ModelError, match="not a HandModel's state_dict"):
        m.load_state_dict({k: v for k, v in sd.items() if k != "_extra_state"})
    with pytest.raises(RuntimeError, match="Missing key.*chain_offsets"):  # no hand at all: torch's strict check
        m.load_state_dict(nn.Linear(2, 2).state_dict())
    extra = dict(sd["_extra_state"], frames=["palm"])
    with pytest.raises(ModelError, match="another topology"):
        m.load_state_dict(dict(sd, _extra_state=extra))
    urdf_model = HandModel.from_urdf(HandShape().to_urdf())
    assert "shape_vector" not in urdf_model.state_dict() and urdf_model.hand_shape() is None
    with pytest.raises(ModelError, match="built from a HandShape"):
        urdf_model.load_state_dict(sd)
    with pytest.raises(ModelError, match="no shape vector"):
        m.load_state_dict(urdf_model.state_dict())
    # nothing loaded on a failure, and a non-strict load without the hand keeps it
    p = random_poses(m, 2)
    k = m.keypoints(p)
    m.load_state_dict({}, strict=False)
    assert torch.equal(m.keypoints(p), k) and torch.equal(m.segment_means_local, HandModel().segment_means_local)


# ---------------------------------------------------------------------------------------------------- learnable


def test_learnable_shape_is_a_parameter():
    m = HandModel(learnable_shape=True, dtype=torch.float64)
    assert [n for n, _ in m.named_parameters()] == ["shape_vector"]
    assert isinstance(m.shape_vector, nn.Parameter) and m.shape_vector.shape == (52,)
    assert set(m.state_dict()) == _HAND_KEYS | {"shape_vector"}
    assert not any(p.requires_grad for p in HandModel().parameters())  # a fixed hand has no parameters
    p = random_poses(m, 3, seed=2)
    loss = m.keypoints(p).square().sum() + m.gaussians(p)[1].sum() + m.segment_covariances_local.sum()
    loss.backward()
    assert m.shape_vector.grad is not None and m.shape_vector.grad.abs().sum() > 0
    # lengths only move keypoints beyond their joints: the index finger's distal length never moves the wrist
    (g,) = torch.autograd.grad(m.keypoints(p)[:, 0].sum(), m.shape_vector)
    assert g[HandShape.vector_names().index("index_length_2")] == 0
    with pytest.raises(ModelError, match="learnable_shape=True needs a HandShape"):
        HandModel(HandShape().to_urdf(), learnable_shape=True)
    with pytest.raises(ModelError, match="needs backend='native'"):
        HandModel(learnable_shape=True, backend="pk")


def _shape_functions(model, pose):
    """Keypoints, Gaussians and both for a subset of the shape vector (one entry of each kind: length, radius,
    base, thumb angle, wrist, palm radius) as functions of the shape vector, by ``functional_call``."""
    v0 = model.shape_vector.detach().clone()
    names = HandShape.vector_names()
    picked = torch.tensor([names.index(n) for n in ("index_length_1", "thumb_radius_0", "little_base_x",
                                                    "thumb_yaw", "wrist_y", "palm_radius")])  # fmt: skip

    def state(v):
        return functional_call(model, {"shape_vector": v}, (pose,))

    def keypoints(v):
        return state(v).keypoints

    def gaussians(v):
        st = state(v)
        return st.means, st.covariances

    def some(sub):
        st = state(v0.index_put((picked,), sub))
        return st.keypoints, st.covariances

    return v0, keypoints, gaussians, some, v0[picked]


def test_learnable_shape_gradcheck():
    """Keypoints and Gaussians in float64 against finite differences in the shape vector: the full Jacobian of
    the keypoints, random projections (``fast_mode``) for the Gaussians and the second derivatives."""
    m = HandModel(learnable_shape=True, dtype=torch.float64)
    v0, keypoints, gaussians, some, sub = _shape_functions(m, random_poses(m, 1, seed=4))
    assert torch.autograd.gradcheck(keypoints, (v0.clone().requires_grad_(True),))
    assert torch.autograd.gradcheck(gaussians, (v0.clone().requires_grad_(True),), fast_mode=True)
    assert torch.autograd.gradgradcheck(some, (sub.clone().requires_grad_(True),), fast_mode=True)


@pytest.mark.slow
def test_learnable_shape_gradcheck_full():
    """The same without random projections: full first and second derivatives (about 40 s)."""
    m = HandModel(learnable_shape=True, dtype=torch.float64)
    v0, keypoints, gaussians, some, sub = _shape_functions(m, random_poses(m, 1, seed=4))
    assert torch.autograd.gradcheck(gaussians, (v0.clone().requires_grad_(True),))
    assert torch.autograd.gradgradcheck(some, (sub.clone().requires_grad_(True),))


def test_vmap_over_hands():
    """One hand per pose: vmap over shape vectors and poses through functional_call, as separate models give."""
    m = HandModel(learnable_shape=True, dtype=torch.float64)
    scales = (0.9, 1.0, 1.2)
    V = torch.stack([HandShape().scaled(s).to_vector() for s in scales])
    P = random_poses(m, 3, seed=14)
    k = torch.func.vmap(lambda v, p: functional_call(m, {"shape_vector": v}, (p,)).keypoints)(V, P)
    for i, s in enumerate(scales):
        one = HandModel.from_shape(HandShape().scaled(s), dtype=torch.float64, learnable_shape=True)
        torch.testing.assert_close(k[i], one.keypoints(P[i]), rtol=0, atol=1e-15)


def test_learnable_state_dict_round_trips():
    """A learnable hand and a fixed one load each other's state_dicts (the learnable one saves the derived
    tensors too); a trained shape vector carries over."""
    learn = HandModel(learnable_shape=True, dtype=torch.float64)
    before = learn.segment_variances
    with torch.no_grad():
        learn.shape_vector.mul_(1.1)
    torch.testing.assert_close(learn.segment_variances, 1.21 * before)  # the principal axes follow the shape
    fixed = HandModel(dtype=torch.float64)
    fixed.load_state_dict(learn.state_dict())
    p = random_poses(fixed, 3, seed=6)
    torch.testing.assert_close(fixed.keypoints(p), learn.keypoints(p), rtol=0, atol=1e-15)
    assert fixed.urdf == learn.hand_shape().to_urdf()
    again = HandModel(learnable_shape=True, dtype=torch.float64)
    again.load_state_dict(HandModel.from_shape(HandShape().scaled(1.2), dtype=torch.float64).state_dict())
    torch.testing.assert_close(again.shape_vector.detach(), HandShape().scaled(1.2).to_vector())
    assert again.float().shape_vector.dtype == torch.float32 and again.keypoints(p.float()).dtype == torch.float32


# ---------------------------------------------------------------------------------------------------- torch-native


def test_vmap_and_jacrev_over_keypoints(model64):
    p = random_poses(model64, 3, seed=7)
    # the default settings: the value checks step aside under vmap (tests/test_transforms.py)
    torch.testing.assert_close(torch.func.vmap(model64.keypoints)(p), model64.keypoints(p), rtol=0, atol=1e-15)
    means, covs = torch.func.vmap(model64.gaussians)(p)
    torch.testing.assert_close(covs, model64.gaussians(p)[1], rtol=0, atol=1e-15)
    J = torch.func.vmap(torch.func.jacrev(model64.keypoints))(p)  # (4, 21, 3, 27)
    J_ref = torch.autograd.functional.jacobian(model64.keypoints, p[1])
    torch.testing.assert_close(J[1], J_ref, rtol=0, atol=1e-13)
    _, J_analytic = model64.keypoint_jacobian(p)  # the same columns, but the palm rotation's (a local increment)
    cols = [*range(3), *range(6, 27)]
    torch.testing.assert_close(J[..., cols], J_analytic[..., cols], rtol=0, atol=1e-12)
    J1 = torch.func.jacrev(model64.keypoints)(p[0])  # jacrev alone: the same numbers
    torch.testing.assert_close(J1, J[0], rtol=0, atol=0)


def test_gradcheck_and_gradgradcheck_over_the_pose(model64):
    p = random_poses(model64, 1, seed=8).requires_grad_(True)
    assert torch.autograd.gradcheck(model64.keypoints, (p,))
    assert torch.autograd.gradcheck(model64.gaussians, (p,), fast_mode=True)
    assert torch.autograd.gradgradcheck(model64.keypoints, (p,), fast_mode=True)
    assert torch.autograd.gradgradcheck(model64.gaussians, (p,), fast_mode=True)
    # pytorch-kinematics' analytic backward gave wrong second derivatives: the native chain is exact
    pk_model = HandModel(dtype=torch.float64, backend="pk")
    # (full mode: fast mode draws random directions, and some of them miss the error)
    assert not torch.autograd.gradgradcheck(pk_model.keypoints, (p,), raise_exception=False)


@pytest.mark.slow
def test_gradgradcheck_full(model64):
    p = random_poses(model64, 1, seed=9).requires_grad_(True)
    assert torch.autograd.gradgradcheck(model64.keypoints, (p,))
    assert torch.autograd.gradgradcheck(model64.gaussians, (p,))


def test_autocast_cpu_bfloat16(model32):
    """Under bfloat16 autocast the geometry runs in float32: the same keypoints and Gaussians as without (0.1 mm
    allowed, 0 found); bfloat16 poses (a network's output under autocast) are cast up, and gradients flow."""
    p = random_poses(model32, 8, seed=10)
    k32, (mu32, C32) = model32.keypoints(p), model32.gaussians(p)
    net = nn.Linear(27, 27)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        k, (mu, C) = model32.keypoints(p), model32.gaussians(p)
        out = net(p)
        assert out.dtype == torch.bfloat16
        k_net = model32.keypoints(out)
    assert k.dtype == mu.dtype == C.dtype == k_net.dtype == torch.float32
    assert (k - k32).abs().max() < 1e-4 and (mu - mu32).abs().max() < 1e-4
    assert (C - C32).abs().max() <= 1e-6 * C32.abs().max()
    torch.testing.assert_close(k_net, model32.keypoints(out.float()), rtol=0, atol=0)
    k_net.square().sum().backward()
    assert net.weight.grad is not None and torch.isfinite(net.weight.grad).all()
    with pytest.raises(DTypeError):  # outside autocast a 16-bit pose is still an error
        model32.keypoints(p.bfloat16())


@pytest.mark.gpu
def test_autocast_cuda_float16():
    m = HandModel().cuda()
    p = random_poses(m, 8, seed=11)
    with torch.autocast("cuda", dtype=torch.float16):
        k = m.keypoints(p)
        k_half = m.keypoints(p.half())
    assert k.dtype == torch.float32 and (k - m.keypoints(p)).abs().max() < 1e-4
    torch.testing.assert_close(k_half, m.keypoints(p.half().float()), rtol=0, atol=0)


@pytest.mark.slow
def test_compile_fullgraph(model32):
    """With the default settings (the value checks step aside while traced), keypoints and Gaussians compile
    into one graph each (small batch: about 50 s of compilation on a 2-core CPU) and give the eager values."""
    p = random_poses(model32, 4, seed=12)
    torch._dynamo.reset()
    keypoints = torch.compile(model32.keypoints, fullgraph=True)
    gaussians = torch.compile(model32.gaussians, fullgraph=True)
    torch.testing.assert_close(keypoints(p), model32.keypoints(p), rtol=0, atol=1e-6)
    for a, b in zip(gaussians(p), model32.gaussians(p)):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-8)
    learn = HandModel(learnable_shape=True)
    assert torch._dynamo.explain(learn.keypoints)(p).graph_break_count == 0


@pytest.mark.slow
def test_export(model32):
    class Keypoints(nn.Module):
        def __init__(self, model):
            super().__init__()
            self.model = model

        def forward(self, pose):
            return self.model.keypoints(pose)

    p = random_poses(model32, 3, seed=13)
    exported = torch.export.export(Keypoints(model32), (p,))
    torch.testing.assert_close(exported.module()(p), model32.keypoints(p), rtol=0, atol=0)
