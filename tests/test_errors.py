"""The shape checker and the value-check switch of torchhand.errors."""

import numpy as np
import pytest
import torch

from torchhand.errors import (
    FileFormatError,
    NonFiniteError,
    ShapeError,
    TorchhandError,
    check_finite,
    check_shape,
    check_tensor,
    set_value_checks,
    value_checks,
)


def test_check_shape_binds_letters_and_ellipsis():
    assert check_shape(torch.zeros(2, 5, 3), "B N 3") == {"B": 2, "N": 5}
    assert check_shape(torch.zeros(4, 2, 21, 3), "... 21 3") == {}
    with pytest.raises(ShapeError, match=r"expected shape \(B B\), got \(2, 3\)"):
        check_shape(torch.zeros(2, 3), "B B")
    with pytest.raises(ShapeError, match="got <class|got list"):
        check_shape([1, 2], "2")


def test_check_shape_across_calls_names_the_earlier_size():
    sizes = {}
    check_shape(np.zeros((7, 3)), ("T", 3), "points", sizes=sizes)
    check_shape((7,), ("T",), "loglik", sizes=sizes)  # a shape tuple, e.g. an HDF5 dataset's
    with pytest.raises(FileFormatError, match=r"f.h5: mask: expected shape \(T N\), got \(6, 2\) \(T = 7 elsewhere\)"):
        check_shape(np.zeros((6, 2)), "T N", "f.h5: mask", error=FileFormatError, sizes=sizes)
    assert issubclass(FileFormatError, TorchhandError)


def test_check_tensor_wants_a_float_tensor():
    with pytest.raises(ShapeError, match="torch.Tensor"):
        check_tensor(np.zeros(3), "3", "x")
    with pytest.raises(TorchhandError, match="floating"):
        check_tensor(torch.zeros(3, dtype=torch.long), "3", "x")


def test_value_check_switch_restores_the_previous_setting():
    nan = torch.tensor([float("nan")])
    with pytest.raises(NonFiniteError, match="1 NaN and 0 inf"):
        check_finite(nan, "x")
    with value_checks(False):
        check_finite(nan, "x")
        with value_checks(True), pytest.raises(NonFiniteError):
            check_finite(nan, "x")
        check_finite(nan, "x")
    assert set_value_checks(False) is True
    try:
        check_finite(nan, "x")
    finally:
        assert set_value_checks(True) is False
    with pytest.raises(NonFiniteError):
        check_finite(nan, "x")


def test_value_checks_step_aside_under_a_transform():
    """Under vmap a check cannot read the data (bool of a batched tensor): it is skipped, not an error."""
    nan = torch.tensor([[1.0], [float("nan")]])

    def checked(x):
        check_finite(x, "x")
        return x

    torch.testing.assert_close(torch.func.vmap(checked)(nan), nan, equal_nan=True)
    with pytest.raises(NonFiniteError):  # eager mode checks, the setting untouched
        checked(nan)
