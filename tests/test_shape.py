from pathlib import Path

import pytest
import torch

from torchhand.errors import ModelError, NonFiniteError, ShapeError, TorchhandError
from torchhand.hand.model import HandModel
from torchhand.hand.shape import HandShape

ROOT = Path(__file__).resolve().parent.parent


def test_committed_urdf_is_up_to_date():
    for side in ("right", "left"):
        assert (ROOT / "assets" / f"hand_{side}.urdf").read_text() == HandShape().to_urdf(side)


def test_default_is_adult_sized():
    s = HandShape()
    assert 0.175 < s.hand_length < 0.20
    assert 0.075 < s.palm_width < 0.092


def test_save_load_round_trip(tmp_path):
    s = HandShape().scaled(1.1)
    s.save(tmp_path / "hand.json")
    assert HandShape.load(tmp_path / "hand.json") == s
    assert not list(tmp_path.glob(".*tmp*"))


def test_unreadable_shape_file(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text("{ not json")
    with pytest.raises(ModelError, match="cannot be read"):
        HandShape.load(bad)
    bad.write_text('{"format": "torchhand.shape", "lengths": [[1, 2]]}')
    with pytest.raises(TorchhandError):
        HandShape.load(bad)
    with pytest.raises(ModelError):
        HandShape.load(tmp_path / "missing.json")


def test_bad_shapes_raise():
    with pytest.raises(ShapeError):
        HandShape(lengths=((0.04, 0.03, 0.02),) * 4)
    with pytest.raises(ModelError):
        HandShape(palm_radius=-1.0)
    with pytest.raises(ModelError):
        HandShape().scaled(0.0)


def test_scaled_scales_keypoints():
    m1, m2 = (
        HandModel(dtype=torch.float64),
        HandModel.from_shape(HandShape().scaled(1.2), dtype=torch.float64),
    )
    p = m1.rest_pose()
    p[6:] = m1.random_pose(generator=torch.Generator().manual_seed(0))[6:]
    assert torch.allclose(m2.keypoints(p), 1.2 * m1.keypoints(p), atol=1e-12)


@pytest.mark.parametrize("scale", [0.8, 1.0, 1.2])
def test_from_keypoints_reproduces_skeleton(scale, model64):
    g = torch.Generator().manual_seed(int(scale * 10))
    R = torch.linalg.qr(torch.randn(3, 3, generator=g, dtype=torch.float64))[0]
    R = R * torch.det(R).sign()
    k = model64.keypoints(model64.rest_pose()) * scale @ R.T + torch.tensor([0.1, -0.2, 0.3], dtype=torch.float64)
    shape = HandShape.from_keypoints(k)
    m = HandModel.from_shape(shape, dtype=torch.float64)
    fit = m.fit_keypoints(k)
    err = (m.keypoints(fit) - k).norm(dim=-1).mean()
    assert err < 1e-3


def test_from_keypoints_bad_input():
    with pytest.raises(ShapeError):
        HandShape.from_keypoints(torch.zeros(20, 3))
    with pytest.raises(ModelError):
        HandShape.from_keypoints(torch.full((21, 3), float("nan")))


def test_item5_a_scaled_hand_is_named_for_its_scale_and_known_by_its_values():
    """``scaled()`` kept the name "default", so files could not tell a 0.85x hand from the default one; now the
    name says the scale, and a hand's identity is its values (``same_shape``), not its name."""
    default = HandShape()
    small = default.scaled(0.85)
    assert small.name == "default_x0.85" and default.scaled(1.1, name="big").name == "big"
    assert small.scaled(2.0).name == "default_x0.85_x2"
    assert not small.same_shape(default) and small.same_shape(HandShape.from_dict({**small.to_dict(), "name": "x"}))
    assert default.same_shape(default.scaled(1.0)) and default.scaled(1.0).name == "default_x1"
    assert 'name="torchhand_right_default_x0.85"' in small.to_urdf()


def test_shape_file_errors_name_the_file(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text('{"format": "torchhand.shape", "lengths": [[1, 2]]}')
    with pytest.raises(TorchhandError, match="bad.json"):
        HandShape.load(bad)


# ---------------------------------------------------------------------------------------------- flat vector
def _sampled(n=3):
    from torchhand.hand.anthropometry import sample_shapes

    return sample_shapes(n, generator=torch.Generator().manual_seed(5))


def test_vector_names_and_size():
    names = HandShape.vector_names()
    assert len(names) == len(set(names)) == 52 == HandShape().to_vector().shape[0]
    assert names[:3] == ("thumb_length_0", "thumb_length_1", "thumb_length_2") and names[-1] == "palm_radius"
    v = HandShape().to_vector()
    assert v.dtype == torch.float64 and v.dim() == 1
    assert v[names.index("middle_base_y")] == HandShape().bases[2][1]
    assert v[names.index("thumb_yaw")] == HandShape().thumb_rpy[2]


@pytest.mark.parametrize("which", ["default", "scaled", "sampled"])
def test_vector_round_trip_is_exact(which):
    shapes = {"default": [HandShape()], "scaled": [HandShape().scaled(0.87), HandShape().scaled(1.13)]}
    for s in shapes.get(which) or _sampled():
        v = s.to_vector()
        back = HandShape.from_vector(v, name=s.name)
        assert back == s
        assert torch.equal(back.to_vector(), v)
        assert HandShape.from_vector(v.numpy().tolist(), side="left", name=s.name) == s
        assert s.to_vector(dtype=torch.float32).dtype == torch.float32


def test_vector_bad_input():
    v = HandShape().to_vector()
    with pytest.raises(ShapeError):
        HandShape.from_vector(v[:51])
    with pytest.raises(ShapeError):
        HandShape.from_vector(v.reshape(4, 13))
    with pytest.raises(ShapeError):
        HandShape.from_vector("not numbers")
    bad = v.clone()
    bad[7] = float("nan")
    with pytest.raises(NonFiniteError, match="middle_length_1"):
        HandShape.from_vector(bad)
    for i in (0, 20, 51):
        bad = v.clone()
        bad[i] = -0.01
        with pytest.raises(ModelError, match=HandShape.vector_names()[i]):
            HandShape.from_vector(bad)
    with pytest.raises(ModelError):
        HandShape.from_vector(v, side="both")
