import json
import math

import pytest
import torch

from torchhand.errors import (
    DTypeError,
    FileFormatError,
    NonFiniteError,
    ObservationError,
    ShapeError,
    TorchhandError,
)
from torchhand.observe.cameras import Cameras, check_visibility, default_rig, look_at


def _rotation(axis_angle: torch.Tensor) -> torch.Tensor:
    """Rotation matrices from axis-angle vectors (..., 3) by the exponential map."""
    theta = axis_angle.norm(dim=-1, keepdim=True)[..., None]
    k = axis_angle / axis_angle.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    zero = torch.zeros_like(k[..., 0])
    Kx = torch.stack(
        [zero, -k[..., 2], k[..., 1], k[..., 2], zero, -k[..., 0], -k[..., 1], k[..., 0], zero], -1
    ).reshape(*k.shape[:-1], 3, 3)
    eye = torch.eye(3, dtype=k.dtype).expand_as(Kx)
    return eye + torch.sin(theta) * Kx + (1 - torch.cos(theta)) * Kx @ Kx


def _random_rig(c: int = 3, dtype=torch.float64, seed: int = 0) -> Cameras:
    g = torch.Generator().manual_seed(seed)
    R = _rotation(torch.randn(c, 3, generator=g, dtype=dtype))
    T = torch.eye(4, dtype=dtype).repeat(c, 1, 1)
    T[:, :3, :3] = R
    T[:, :3, 3] = torch.randn(c, 3, generator=g, dtype=dtype) * 0.1 + torch.tensor([0, 0, 1.0], dtype=dtype)
    K = torch.tensor([[300.0, 0.5, 40.0], [0.0, 280.0, 30.0], [0.0, 0.0, 1.0]], dtype=dtype).repeat(c, 1, 1)
    K[:, 0, 0] += torch.arange(c, dtype=dtype) * 10
    return Cameras(K, T, (61, 81))


def test_project_known_point():
    K = torch.tensor([[[100.0, 0.0, 31.5], [0.0, 120.0, 23.5], [0.0, 0.0, 1.0]]])
    T = torch.eye(4)[None].clone()
    T[0, :3, 3] = torch.tensor([0.0, 0.0, 2.0])
    cams = Cameras(K, T, (48, 64))
    uv, depth = cams.project(torch.tensor([[0.1, -0.2, 0.0]]))
    # x_cam = (0.1, -0.2, 2): u = 100 * 0.1 / 2 + 31.5, v = 120 * -0.2 / 2 + 23.5
    assert uv.shape == (1, 1, 2) and depth.shape == (1, 1)
    torch.testing.assert_close(uv[0, 0], torch.tensor([36.5, 11.5]))
    torch.testing.assert_close(depth[0, 0], torch.tensor(2.0))


def test_project_rotated_known_point():
    # camera at (1, 0, 0) looking along world -x, image up = world +z
    T = look_at(torch.tensor([[1.0, 0.0, 0.0]], dtype=torch.float64), torch.zeros(1, 3, dtype=torch.float64))
    K = torch.tensor([[[200.0, 0.0, 50.0], [0.0, 200.0, 40.0], [0.0, 0.0, 1.0]]], dtype=torch.float64)
    cams = Cameras(K, T, (81, 101))
    # world (0, 0.1, 0.2): depth 1; facing -x with z up, world +y is image right (u > cx) and +z is up (v < cy)
    uv, depth = cams.project(torch.tensor([[0.0, 0.1, 0.2]], dtype=torch.float64))
    torch.testing.assert_close(depth[0, 0], torch.tensor(1.0, dtype=torch.float64))
    torch.testing.assert_close(uv[0, 0], torch.tensor([50.0 + 20.0, 40.0 - 40.0], dtype=torch.float64))


def test_project_shapes_and_batch_dims():
    cams = _random_rig(3)
    pts = torch.randn(2, 5, 7, 3, dtype=torch.float64) * 0.1
    uv, depth = cams.project(pts)
    assert uv.shape == (2, 5, 3, 7, 2) and depth.shape == (2, 5, 3, 7)
    uv1, depth1 = cams.project(pts[1, 2])
    torch.testing.assert_close(uv[1, 2], uv1)
    torch.testing.assert_close(depth[1, 2], depth1)


def test_project_matches_kornia_pinhole():
    cams = _random_rig(4)
    pts = torch.randn(4, 9, 3, dtype=torch.float64) * 0.1
    uv, _ = cams.project(pts[0])
    ref = cams.pinhole().project(pts[0].expand(4, 9, 3))
    torch.testing.assert_close(uv, ref)


def test_centers_map_to_camera_origin():
    cams = _random_rig(5)
    c = cams.centers()
    x_cam = (cams.R @ c[..., None])[..., 0] + cams.t
    torch.testing.assert_close(x_cam, torch.zeros_like(x_cam))


@pytest.mark.parametrize("n", [1, 2, 3, 5, 8, 12])
def test_default_rig_looks_at_center(n):
    center = (0.1, -0.2, 0.3)
    cams = default_rig(n, distance=0.5, resolution=64, center=center)
    assert cams.num_cameras == n and cams.image_size == (64, 64)
    c = torch.tensor(center)
    torch.testing.assert_close((cams.centers() - c).norm(dim=-1), torch.full((n,), 0.5))
    uv, depth = cams.project(c[None])
    torch.testing.assert_close(uv[:, 0], torch.full((n, 2), 31.5), atol=1e-4, rtol=0)
    torch.testing.assert_close(depth[:, 0], torch.full((n,), 0.5), atol=1e-5, rtol=0)


def test_default_rig_not_coplanar_and_frames_hand_region():
    cams = default_rig(8, distance=0.45, resolution=256)
    centred = cams.centers() - cams.centers().mean(0)
    assert torch.linalg.matrix_rank(centred.double(), tol=1e-3) == 3
    # points on the bounding sphere of a 0.25 m region all project into every image, and the region is big
    g = torch.Generator().manual_seed(0)
    d = torch.randn(2000, 3, generator=g)
    sphere = 0.125 * d / d.norm(dim=-1, keepdim=True)
    uv, depth = cams.project(sphere)
    assert bool(cams.in_image(uv, depth).all())
    span = uv[..., 0].amax(-1) - uv[..., 0].amin(-1)
    assert bool((span > 0.7 * 256).all())


def test_default_rig_fov_and_bad_arguments():
    cams = default_rig(2, resolution=100, fov_deg=90.0)
    torch.testing.assert_close(cams.K[:, 0, 0], torch.full((2,), 50.0))
    with pytest.raises(TorchhandError):
        default_rig(0)
    with pytest.raises(TorchhandError):
        default_rig(4, distance=0.1)


def test_to_dtype_and_getitem():
    cams = default_rig(4, resolution=32)
    c64 = cams.to(dtype=torch.float64)
    assert c64.K.dtype == torch.float64 and c64.T_cam_world.dtype == torch.float64
    sub = cams[[0, 2]]
    assert sub.num_cameras == 2
    torch.testing.assert_close(sub.K, cams.K[[0, 2]])
    assert cams[1].num_cameras == 1


def test_json_round_trip(tmp_path):
    cams = _random_rig(3)
    path = tmp_path / "rig.json"
    cams.save(path)
    back = Cameras.load(path, dtype=torch.float64)
    assert back.image_size == cams.image_size
    assert torch.equal(back.K, cams.K) and torch.equal(back.T_cam_world, cams.T_cam_world)
    assert [p.name for p in tmp_path.iterdir()] == ["rig.json"]  # no temporary file left behind
    cams.save(path)  # overwrite in place
    assert Cameras.load(path).K.dtype == torch.float32


@pytest.mark.parametrize(
    "text",
    [
        "not json {",
        "[1, 2, 3]",
        json.dumps({"format": "something else", "version": 1}),
        json.dumps({"format": "torchhand.cameras", "version": 99}),
        json.dumps({"format": "torchhand.cameras", "version": 1, "K": []}),
        json.dumps({"format": "torchhand.cameras", "version": 1, "image_size": [4, 4], "K": "x", "T_cam_world": 1}),
    ],
)
def test_from_json_malformed_raises(text):
    with pytest.raises(FileFormatError):
        Cameras.from_json(text)


def test_load_malformed_file_names_path(tmp_path):
    cams = _random_rig(2)
    data = cams.to_dict()
    data["T_cam_world"][0][0][0] = 2.0  # not a rotation any more
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(data))
    with pytest.raises(FileFormatError, match="bad.json"):
        Cameras.load(path)


def _valid_parts():
    cams = _random_rig(2, dtype=torch.float32)
    return cams.K.clone(), cams.T_cam_world.clone(), cams.image_size


def test_bad_inputs_raise_typed_errors():
    K, T, size = _valid_parts()
    with pytest.raises(ShapeError, match=r"K: expected shape \(C 3 3\)"):
        Cameras(K[:, :2], T, size)
    with pytest.raises(ShapeError):
        Cameras(K, T[:1], size)
    with pytest.raises(ShapeError):
        Cameras(K, T, (0, 10))
    with pytest.raises(DTypeError):
        Cameras(K.long(), T, size)
    bad = K.clone()
    bad[0, 0, 2] = float("nan")
    with pytest.raises(NonFiniteError):
        Cameras(bad, T, size)
    bad = K.clone()
    bad[1, 1, 1] = -5.0
    with pytest.raises(TorchhandError, match="focal"):
        Cameras(bad, T, size)
    scaled = T.clone()
    scaled[0, :3, :3] *= 1.01
    with pytest.raises(TorchhandError, match="rotation"):
        Cameras(K, scaled, size)
    mirrored = T.clone()
    mirrored[1, :3, 0] *= -1  # det = -1
    with pytest.raises(TorchhandError, match="rotation"):
        Cameras(K, mirrored, size)
    with pytest.raises(TorchhandError):
        Cameras(K, T.double(), size)


def test_check_visibility_passes_and_names_failing_camera():
    cams = default_rig(4, resolution=64)
    box = (torch.full((3,), -0.1), torch.full((3,), 0.1))
    check_visibility(cams, box)
    check_visibility(cams, torch.randn(10, 3) * 0.05)
    # camera 2 turned around: the centre is behind it
    T = cams.T_cam_world.clone()
    flip = torch.diag(torch.tensor([-1.0, 1.0, -1.0]))  # rotation by pi about the camera's y axis
    T[2, :3, :3] = flip @ T[2, :3, :3]
    T[2, :3, 3] = flip @ T[2, :3, 3]
    with pytest.raises(ObservationError, match=r"camera\(s\) \[2\].*behind"):
        check_visibility(Cameras(cams.K, T, cams.image_size), box)
    # camera 1 turned by 60 degrees: the centre is in front of it but outside its narrow image
    T = cams.T_cam_world.clone()
    turn = _rotation(torch.tensor([0.0, math.pi / 3, 0.0]))
    T[1, :3, :3] = turn @ T[1, :3, :3]
    T[1, :3, 3] = turn @ T[1, :3, 3]
    rig = Cameras(cams.K, T, cams.image_size)
    small = (torch.full((3,), -0.01), torch.full((3,), 0.01))
    with pytest.raises(ObservationError, match=r"camera\(s\) \[1\].*image"):
        check_visibility(rig, small)
    with pytest.raises(ObservationError, match=r"camera\(s\) \[1\]"):
        check_visibility(rig, torch.zeros(1, 3))


@pytest.mark.gpu
@pytest.mark.gpu
def test_project_on_cuda_matches_cpu():
    cams = _random_rig(3, dtype=torch.float32)
    pts = torch.randn(20, 3) * 0.1
    uv, depth = cams.project(pts)
    uv_g, depth_g = cams.to("cuda").project(pts.cuda())
    torch.testing.assert_close(uv_g.cpu(), uv, atol=1e-3, rtol=1e-5)
    torch.testing.assert_close(depth_g.cpu(), depth)
