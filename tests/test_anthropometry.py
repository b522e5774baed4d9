"""Random hands from anthropometry: reproducible, the published statistics, valid models, both sides."""

import pytest
import torch

from torchhand.errors import ModelError, TorchhandError
from torchhand.hand.anthropometry import ANTHROPOMETRY, sample_shape_vectors, sample_shapes
from torchhand.hand.model import HandModel
from torchhand.hand.shape import HandShape

N = 3000


def _lengths_and_breadths(vectors):
    names = HandShape.vector_names()
    col = {n: i for i, n in enumerate(names)}
    v = vectors
    length = (
        v[:, col["middle_base_y"]] - v[:, col["wrist_y"]] + v[:, [col[f"middle_length_{i}"] for i in range(3)]].sum(-1)
    )
    breadth = (v[:, col["little_base_x"]] - v[:, col["index_base_x"]]).abs() + 2 * v[:, col["palm_radius"]]
    return length, breadth


def test_seeded_reproducibility():
    a, ma = sample_shape_vectors(20, generator=torch.Generator().manual_seed(3))
    b, mb = sample_shape_vectors(20, generator=torch.Generator().manual_seed(3))
    c, _ = sample_shape_vectors(20, generator=torch.Generator().manual_seed(4))
    assert torch.equal(a, b) and torch.equal(ma, mb) and not torch.equal(a, c)
    prefix, _ = sample_shape_vectors(7, generator=torch.Generator().manual_seed(3))
    assert torch.equal(prefix, a[:7])  # the first k hands of n are the k hands
    s1 = sample_shapes(20, generator=torch.Generator().manual_seed(3))
    assert all(torch.equal(s.to_vector(), v) for s, v in zip(s1, a, strict=True))


@pytest.mark.parametrize("sex", ["female", "male"])
def test_hand_length_and_breadth_match_the_table(sex):
    v, male = sample_shape_vectors(N, generator=torch.Generator().manual_seed(11), sex=sex)
    assert bool((male == (sex == "male")).all())
    length, breadth = _lengths_and_breadths(v)
    shapes = [HandShape.from_vector(x) for x in v[:50]]  # the vector formulas are the shape's own
    assert length[:50].tolist() == pytest.approx([s.hand_length for s in shapes], rel=1e-12)
    assert breadth[:50].tolist() == pytest.approx([s.palm_width for s in shapes], rel=1e-12)
    for values, key in ((length, "hand_length"), (breadth, "hand_breadth")):
        mean, sd = ANTHROPOMETRY[sex][key]
        # 4 standard errors of the mean and of the SD
        assert abs(values.mean().item() - mean) < 4 * sd / N**0.5
        assert abs(values.std().item() - sd) < 4 * sd / (2 * N) ** 0.5
    ratio = breadth / length
    assert 0.3 < ratio.min() and ratio.max() < 0.6
    mean, sd = ANTHROPOMETRY[sex]["index_pip_breadth"]
    pip = 2 * v[:, HandShape.vector_names().index("index_radius_0")]
    assert abs(pip.mean().item() - mean) < 4 * sd / N**0.5
    assert 0.15 < (pip / breadth).min() and (pip / breadth).max() < 0.35


def test_mixed_sexes_and_options():
    v, male = sample_shape_vectors(N, generator=torch.Generator().manual_seed(2))
    assert 0.45 < male.double().mean() < 0.55
    length, _ = _lengths_and_breadths(v)
    assert length[male].mean() > length[~male].mean() + 0.008
    flat, _ = sample_shape_vectors(10, generator=torch.Generator().manual_seed(2), proportion_spread=0.0)
    base = HandShape().to_vector()
    ratio = flat[:, :15] / base[:15]  # lengths: a uniform scale of the default when proportions do not vary
    assert torch.allclose(ratio, ratio[:, :1].expand_as(ratio), rtol=1e-12)
    assert sample_shape_vectors(0)[0].shape == (0, 52)
    with pytest.raises(ModelError):
        sample_shape_vectors(3, sex="other")
    with pytest.raises(TorchhandError):
        sample_shape_vectors(-1)
    with pytest.raises(TorchhandError):
        sample_shape_vectors(3, rho_length_breadth=2.0)
    with pytest.raises(TorchhandError):
        sample_shapes(2, names=["a"])


def test_samples_build_models_and_mirror():
    shapes = sample_shapes(4, generator=torch.Generator().manual_seed(8))
    assert [s.name for s in shapes][0].startswith("sampled_0_")
    g = torch.Generator().manual_seed(0)
    for s in shapes:
        right = HandModel.from_shape(s, dtype=torch.float64)
        left = HandModel.from_shape(s, side="left", dtype=torch.float64)
        pose = right.random_pose(3, generator=g)
        kr, kl = right.keypoints(pose), left.keypoints(pose)
        assert torch.allclose(kl, kr * torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64), atol=1e-6)
        rest = right.keypoints(right.rest_pose())
        assert (rest[9] - rest[0]).norm() > 0  # a real hand
        assert abs((rest[12, 1] - rest[0, 1]).item() - s.hand_length) < 1e-6  # the URDF rounds to 6 digits
