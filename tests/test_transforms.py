"""The hand and the loss under torch's transforms, with the default settings: ``torch.func.vmap`` equals the
batched call, ``jacrev`` equals ``torch.autograd.functional.jacobian``, ``torch.compile(fullgraph=True)`` equals
eager; the value checks run in eager mode and step aside under the transforms."""

import dataclasses
import warnings

import pytest
import torch

from torchhand.errors import NonFiniteError, set_value_checks, value_checks, value_checks_enabled
from torchhand.hand.state import HandState
from torchhand.nn.loss import mixture_nll

from .conftest import random_poses

B, N = 3, 40


@pytest.fixture(scope="module")
def data(model64):
    """Poses ``(B, 27)``, voxel-like points ``(B, N, 3)`` around each pose's segments and a mask with padding."""
    g = torch.Generator().manual_seed(5)
    pose = random_poses(model64, B, seed=21, rot=0.5, trans=0.02)
    means = model64.gaussians(pose)[0]  # (B, 16, 3)
    points = means.repeat(1, 3, 1)[:, :N] + 0.006 * torch.randn(B, N, 3, generator=g, dtype=torch.float64)
    mask = torch.ones(B, N, dtype=torch.bool)
    mask[1, -7:] = False
    return pose, points, mask


def _fields(st: HandState) -> dict[str, torch.Tensor]:
    return {f.name: getattr(st, f.name) for f in dataclasses.fields(st) if getattr(st, f.name) is not None}


def _assert_same(a, b, atol=0.0):
    """Two outputs (tensors, tuples of them or HandStates) equal field by field within ``atol``."""
    if isinstance(a, HandState):
        a, b = _fields(a), _fields(b)
        assert a.keys() == b.keys()
        a, b = list(a.values()), list(b.values())
    if isinstance(a, torch.Tensor):
        a, b = [a], [b]
    assert len(a) == len(b)
    for x, y in zip(a, b):
        torch.testing.assert_close(x, y, rtol=0, atol=atol)


def _functions(model, points, mask):
    """The four public functions of one pose ``(27,)`` (the loss on that frame's points), by name."""
    return {
        "keypoints": model.keypoints,
        "gaussians": model.gaussians,
        "state": model.state,
        "mixture_nll": lambda p: mixture_nll(model, p, points, mask),
    }


NAMES = ("keypoints", "gaussians", "state", "mixture_nll")


@pytest.mark.parametrize("name", NAMES)
def test_vmap_equals_the_batched_call(model64, data, name):
    pose, points, mask = data
    if name == "mixture_nll":
        got = torch.func.vmap(lambda p, x, m: mixture_nll(model64, p, x, m))(pose, points, mask)
        ref = mixture_nll(model64, pose, points, mask)
    else:
        f = _functions(model64, points[0], mask[0])[name]
        got, ref = torch.func.vmap(f)(pose), f(pose)
    _assert_same(got, ref, atol=1e-12)


def test_vmap_of_the_state_with_jacobians(model64, data):
    """All fields, the analytic Jacobians included, and without the slow per-element fallback of a missing
    batching rule (the Jacobian scatter is out of place)."""
    pose = data[0]
    with warnings.catch_warnings():
        warnings.filterwarnings("error", message=".*performance drop.*")
        got = torch.func.vmap(lambda p: model64.state(p, "all"))(pose)
    _assert_same(got, model64.state(pose, "all"), atol=1e-12)


@pytest.mark.parametrize("name", NAMES)
def test_jacrev_equals_autograd(model64, data, name):
    pose, points, mask = data
    f = _functions(model64, points[0], mask[0])[name]
    p = pose[0]
    got = torch.func.jacrev(f)(p)
    if name == "state":  # a HandState of Jacobians, field by field
        for key, J in _fields(got).items():
            ref = torch.autograd.functional.jacobian(lambda q, key=key: getattr(model64.state(q), key), p)
            torch.testing.assert_close(J, ref, rtol=0, atol=1e-12)
        return
    ref = torch.autograd.functional.jacobian(f, p)
    _assert_same(got, ref, atol=1e-12)


def test_jacrev_of_the_loss_in_the_points(model64, data):
    pose, points, mask = data
    f = lambda x: mixture_nll(model64, pose[1], x, mask[1])  # noqa: E731
    J = torch.func.jacrev(f)(points[1])
    torch.testing.assert_close(J, torch.autograd.functional.jacobian(f, points[1]), rtol=0, atol=1e-10)
    assert (J[~mask[1]] == 0).all()  # padding does not count


@pytest.mark.parametrize("name", NAMES)
def test_compile_fullgraph_equals_eager(model64, data, name):
    pose, points, mask = data
    torch._dynamo.reset()
    if name == "mixture_nll":
        fn = lambda p, x, m: mixture_nll(model64, p, x, m)  # noqa: E731
        args = (pose, points, mask)
    else:
        fn, args = _functions(model64, points, mask)[name], (pose,)
    got = torch.compile(fn, fullgraph=True, backend="eager")(*args)
    _assert_same(got, fn(*args), atol=1e-12)


@pytest.mark.slow
def test_compile_with_inductor(model64, data):
    """The default backend: the same values as eager to rounding."""
    pose, points, mask = data
    torch._dynamo.reset()
    keypoints = torch.compile(model64.keypoints, fullgraph=True)
    nll = torch.compile(lambda p, x, m: mixture_nll(model64, p, x, m), fullgraph=True)
    torch.testing.assert_close(keypoints(pose), model64.keypoints(pose), rtol=0, atol=1e-12)
    torch.testing.assert_close(nll(pose, points, mask), mixture_nll(model64, pose, points, mask), rtol=1e-10, atol=0)


# ---------------------------------------------------------------------------------------------------- the checks


def _nan_inputs(data):
    pose, points, mask = data
    bad = pose.clone()
    bad[0, 9] = float("nan")
    return bad, points, mask


def test_the_checks_fire_in_eager_mode(model64, data):
    bad, points, mask = _nan_inputs(data)
    assert value_checks_enabled()
    for name, f in _functions(model64, points, mask).items():
        with pytest.raises(NonFiniteError, match="pose"):
            f(bad)
        with value_checks(False):  # and the switch still turns them off
            out = f(bad)
        assert torch.isnan(out.keypoints if name == "state" else out[0] if name == "gaussians" else out).any()
    bad_points = points.clone()
    bad_points[2, 3, 1] = float("inf")
    with pytest.raises(NonFiniteError, match="points"):
        mixture_nll(model64, data[0], bad_points, mask)
    assert set_value_checks(False) is True
    try:
        assert torch.isfinite(mixture_nll(model64, data[0], bad_points, mask)[:2]).all()
    finally:
        assert set_value_checks(True) is False


def test_the_checks_step_aside_under_the_transforms(model64, data):
    """A NaN pose passes through vmap, jacrev and compile (NaN out, no error): the data is not there to check."""
    bad, points, mask = _nan_inputs(data)
    k = torch.func.vmap(model64.keypoints)(bad)
    assert torch.isnan(k[0]).any() and torch.isfinite(k[1:]).all()  # the joint's digit
    assert torch.isnan(torch.func.jacrev(model64.keypoints)(bad[0])).any()
    assert torch.isnan(torch.func.vmap(lambda p, x, m: mixture_nll(model64, p, x, m))(bad, points, mask)[0])
    torch._dynamo.reset()
    assert torch.isnan(torch.compile(model64.keypoints, fullgraph=True, backend="eager")(bad)[0]).any()
    with pytest.raises(NonFiniteError):  # and eager mode checks again afterwards
        model64.keypoints(bad)


def test_value_checks_enabled_says_where_they_run():
    seen = []

    def probe(x):
        seen.append(value_checks_enabled())
        return x * 2

    x = torch.ones(2, 3, dtype=torch.float64)
    probe(x)
    torch.func.vmap(probe)(x)
    torch.func.jacrev(probe)(x[0])
    torch.func.jacfwd(probe)(x[0])
    torch.func.grad(lambda v: probe(v).sum())(x[0])
    assert seen == [True, False, False, False, False]
    torch._dynamo.reset()
    traced = torch.compile(lambda v: v + 1 if value_checks_enabled() else v - 1, fullgraph=True, backend="eager")
    assert (traced(x) == 0).all()
    with value_checks(False):
        assert not value_checks_enabled()
    assert value_checks_enabled()
