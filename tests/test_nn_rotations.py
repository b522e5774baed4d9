"""torchhand.nn.rotations: the 6D rotation representation."""

import pytest
import torch
from torch.autograd import gradcheck

from torchhand import so3
from torchhand.errors import DTypeError, ShapeError
from torchhand.nn import matrix_to_rotation_6d, rotation_6d_to_matrix


def _rotations(*shape, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    return so3.exp(torch.randn(*shape, 3, generator=g, dtype=dtype) * 2)


def _assert_rotations(R, atol):
    eye = torch.eye(3, dtype=R.dtype).expand_as(R)
    assert torch.allclose(R.transpose(-1, -2) @ R, eye, atol=atol)
    assert torch.allclose(torch.linalg.det(R), torch.ones(R.shape[:-2], dtype=R.dtype), atol=atol)


def test_rotation_to_6d_and_back_is_the_rotation():
    R = _rotations(50)
    x = matrix_to_rotation_6d(R)
    assert x.shape == (50, 6)
    assert torch.equal(x[:, :3], R[:, :, 0]) and torch.equal(x[:, 3:], R[:, :, 1])
    assert torch.allclose(rotation_6d_to_matrix(x), R, atol=1e-12)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_arbitrary_vectors_give_proper_rotations(dtype):
    g = torch.Generator().manual_seed(1)
    x = (torch.randn(200, 6, generator=g) * torch.rand(200, 1, generator=g) * 10).to(dtype)
    R = rotation_6d_to_matrix(x)
    assert R.dtype == dtype and R.shape == (200, 3, 3)
    _assert_rotations(R, 1e-5 if dtype == torch.float32 else 1e-12)
    # Gram-Schmidt: the first column is the first vector's direction, the second lies in the plane of both
    assert torch.allclose(R[..., 0], x[:, :3] / x[:, :3].norm(dim=-1, keepdim=True), atol=1e-6)
    normal = torch.linalg.cross(x[:, :3], x[:, 3:])
    assert torch.allclose((R[..., 1] * normal).sum(-1), torch.zeros(200, dtype=dtype), atol=1e-4)
    assert bool(((R[..., 1] * x[:, 3:]).sum(-1) > 0).all())  # on the second vector's side of the first
    # the map is idempotent on its image and blind to the vectors' scale
    assert torch.allclose(rotation_6d_to_matrix(matrix_to_rotation_6d(R)), R, atol=1e-5)
    assert torch.allclose(rotation_6d_to_matrix(x * 3.5), R, atol=1e-5)


def test_leading_dims_and_batched_equals_singles():
    x = torch.randn(2, 3, 4, 6, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    R = rotation_6d_to_matrix(x)
    assert R.shape == (2, 3, 4, 3, 3)
    singles = torch.stack([rotation_6d_to_matrix(v) for v in x.reshape(-1, 6)]).reshape(2, 3, 4, 3, 3)
    assert torch.allclose(R, singles, atol=1e-14)
    assert matrix_to_rotation_6d(R).shape == (2, 3, 4, 6)
    assert rotation_6d_to_matrix(x[0, 0, 0]).shape == (3, 3)  # no leading dims


def test_gradcheck():
    x = torch.randn(4, 6, generator=torch.Generator().manual_seed(3), dtype=torch.float64, requires_grad=True)
    assert gradcheck(rotation_6d_to_matrix, (x,))
    R = _rotations(3, seed=4).requires_grad_()
    assert gradcheck(matrix_to_rotation_6d, (R,))


def test_bad_input_is_a_typed_error():
    with pytest.raises(ShapeError, match=r"x: expected shape \(\.\.\. 6\)"):
        rotation_6d_to_matrix(torch.zeros(4, 9))
    with pytest.raises(DTypeError, match="x"):
        rotation_6d_to_matrix(torch.zeros(4, 6, dtype=torch.long))
    with pytest.raises(ShapeError, match="R"):
        matrix_to_rotation_6d(torch.zeros(4, 3))
    with pytest.raises(ShapeError, match="R"):
        matrix_to_rotation_6d([[1.0, 0.0, 0.0]])
