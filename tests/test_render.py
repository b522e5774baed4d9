import math

import pytest
import torch
import torch.nn.functional as F

from torchhand.errors import DTypeError, ShapeError, TorchhandError
from torchhand.observe.cameras import Cameras, default_rig
from torchhand.observe.morphology import dilate, erode
from torchhand.observe.render import (
    drop_camera,
    flip_pixels,
    ray_cylinder_hit,
    render_silhouettes,
)


def _rig(n: int = 4, res: int = 48) -> Cameras:
    return default_rig(n, distance=0.45, resolution=res)


def _cylinder_mask(x: torch.Tensor, start: torch.Tensor, end: torch.Tensor, r: float, pad: float = 0.0):
    """Whether points ``x (..., 3)`` lie in the cylinder grown (pad > 0) or shrunk (pad < 0) by ``pad``."""
    axis = end - start
    length = axis.norm()
    a = axis / length
    rel = x - start
    h = rel @ a
    perp = (rel - h[..., None] * a).norm(dim=-1)
    return (h >= -pad) & (h <= length + pad) & (perp <= r + pad)


def _reference(start, end, radius, cams: Cameras, pad: float = 0.0) -> torch.Tensor:
    """Naive renderer: every pixel against every cylinder (grown by ``pad``), no cull, no tiles."""
    B, P, _ = start.shape
    H, W = cams.image_size
    v, u = torch.meshgrid(torch.arange(H, dtype=start.dtype), torch.arange(W, dtype=start.dtype), indexing="ij")
    pix = torch.stack([u, v, torch.ones_like(u)], -1).reshape(-1, 3)
    out = torch.zeros(B, cams.num_cameras, H, W, dtype=torch.bool)
    Kinv = torch.linalg.inv(cams.K.to(start.dtype))
    R, t = cams.R.to(start.dtype), cams.t.to(start.dtype)
    r = radius.expand(B, P) + pad
    for b in range(B):
        for c in range(cams.num_cameras):
            d = pix @ Kinv[c].T
            s = start[b] @ R[c].T + t[c]
            e = end[b] @ R[c].T + t[c]
            a = (e - s) / (e - s).norm(dim=-1, keepdim=True)
            hit = ray_cylinder_hit(d[:, None], (s - pad * a)[None], (e + pad * a)[None], r[b][None])
            out[b, c] = hit.any(-1).view(H, W)
    return out


def _layout(B: int, P: int = 5, seed: int = 0, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    start = (torch.rand(B, P, 3, generator=g, dtype=torch.float64) - 0.5) * 0.12
    direction = torch.randn(B, P, 3, generator=g, dtype=torch.float64)
    direction = direction / direction.norm(dim=-1, keepdim=True)
    length = 0.02 + 0.04 * torch.rand(B, P, 1, generator=g, dtype=torch.float64)
    end = start + direction * length
    radius = 0.004 + 0.008 * torch.rand(P, generator=g, dtype=torch.float64)
    return start.to(dtype), end.to(dtype), radius.to(dtype)


def test_shapes_dtype_and_empty():
    cams = _rig(3, 40)
    s, e, r = _layout(2, 4)
    sil = render_silhouettes(s, e, r, cams)
    assert sil.shape == (2, 3, 40, 40) and sil.dtype == torch.bool
    assert bool(sil.flatten(2).any(-1).all())  # every cylinder set is seen by every camera
    empty = render_silhouettes(s[:, :0], e[:, :0], r[:0], cams)
    assert empty.shape == (2, 3, 40, 40) and not bool(empty.any())


def test_single_cylinder_contains_inside_points_and_excludes_outside():
    cams = _rig(4, 128)
    start = torch.tensor([[[-0.03, -0.01, 0.0]]], dtype=torch.float64)
    end = torch.tensor([[[0.03, 0.02, 0.01]]], dtype=torch.float64)
    r = 0.012
    sil = render_silhouettes(start, end, torch.tensor([r], dtype=torch.float64), cams)[0]
    s0, e0 = start[0, 0], end[0, 0]
    # one pixel spans about depth / f metres; a point that far inside the solid has its nearest pixel on
    foot = 0.6 / float(cams.K[0, 0, 0])
    g = torch.Generator().manual_seed(1)
    x = (torch.rand(40000, 3, generator=g, dtype=torch.float64) - 0.5) * 0.08
    inner = x[_cylinder_mask(x, s0, e0, r, pad=-foot)]
    assert inner.shape[0] > 1000
    uv, depth = cams.project(inner)
    pix = uv.round().long()
    on = sil[torch.arange(4)[:, None], pix[..., 1], pix[..., 0]]
    assert bool(on.all())
    # a point whose whole camera ray stays well outside the solid falls on an off pixel
    outside = x[~_cylinder_mask(x, s0, e0, r, pad=2 * foot)][:4000]
    uv, depth = cams.project(outside)
    centres = cams.centers().to(torch.float64)
    s = torch.linspace(0.0, 2.0, 600, dtype=torch.float64)  # ray samples from the camera to twice the point
    for c in range(4):
        ray = centres[c] + s[:, None, None] * (outside - centres[c])[None]  # (S, M, 3)
        grazing = _cylinder_mask(ray, s0, e0, r, pad=2 * foot).any(0)
        far = outside[~grazing]
        assert far.shape[0] > 500
        uv_c = uv[c][~grazing].round().long()
        assert not bool(sil[c, uv_c[:, 1], uv_c[:, 0]].any())


def test_matches_naive_reference():
    cams = _rig(3, 40)
    s, e, r = _layout(2, 6, seed=3, dtype=torch.float64)
    sil = render_silhouettes(s, e, r, cams.to(dtype=torch.float64))
    # a 1e-5 m pad is ~0.01 px here: only pixels whose ray grazes a rim may differ from the exact reference
    inner = _reference(s, e, r, cams, pad=-1e-5)
    outer = _reference(s, e, r, cams, pad=1e-5)
    assert bool((inner & ~sil).sum() == 0)
    assert bool((sil & ~outer).sum() == 0)
    assert int(inner.sum()) > 0.9 * int(outer.sum())


def test_non_square_image_skew_and_partly_behind_camera():
    cams = _rig(2, 32)
    K = cams.K.clone()
    K[:, 0, 1] = 3.0  # skew
    K[:, 0, 2] = 27.0  # principal point of a 37-wide image
    rig = Cameras(K, cams.T_cam_world, (32, 37))
    s, e, r = _layout(1, 4, seed=5, dtype=torch.float64)
    # a long cylinder that passes behind camera 0
    c0 = rig.centers()[0].double()
    s = torch.cat([s, (c0 * 1.5)[None, None]], 1)
    e = torch.cat([e, torch.zeros(1, 1, 3, dtype=torch.float64)], 1)
    r = torch.cat([r, torch.tensor([0.003], dtype=torch.float64)])
    sil = render_silhouettes(s, e, r, rig.to(dtype=torch.float64))
    inner = _reference(s, e, r, rig, pad=-1e-5)
    outer = _reference(s, e, r, rig, pad=1e-5)
    assert bool((inner & ~sil).sum() == 0) and bool((sil & ~outer).sum() == 0)


def test_batched_equals_loop_and_tiling_is_invisible():
    cams = _rig(4, 50)
    s, e, r = _layout(3, 5, seed=7)
    radius_b = r.expand(3, 5).clone()
    radius_b[1] *= 0.5
    batched = render_silhouettes(s, e, radius_b, cams)
    for b in range(3):
        single = render_silhouettes(s[b : b + 1], e[b : b + 1], radius_b[b], cams)
        assert torch.equal(batched[b : b + 1], single)
    small = render_silhouettes(s, e, radius_b, cams, tile=7, max_elements=500)
    assert torch.equal(small, batched)


def test_valid_mask_drops_cylinders():
    cams = _rig(3, 40)
    s, e, r = _layout(2, 5, seed=2)
    valid = torch.ones(2, 5, dtype=torch.bool)
    valid[0, 1] = False
    valid[1, 4] = False
    sil = render_silhouettes(s, e, r, cams, valid=valid)
    keep0 = [0, 2, 3, 4]
    ref0 = render_silhouettes(s[:1, keep0], e[:1, keep0], r[keep0], cams)
    ref1 = render_silhouettes(s[1:, :4], e[1:, :4], r[:4], cams)
    assert torch.equal(sil[0], ref0[0]) and torch.equal(sil[1], ref1[0])


def test_float64_agrees_with_float32():
    cams = _rig(2, 48)
    s, e, r = _layout(1, 5, seed=4)
    a = render_silhouettes(s, e, r, cams)
    b = render_silhouettes(s.double(), e.double(), r.double(), cams.to(dtype=torch.float64))
    assert int((a != b).sum()) <= 0.002 * a.numel()


def test_render_bad_inputs():
    cams = _rig(2, 16)
    s, e, r = _layout(2, 3)
    with pytest.raises(ShapeError):
        render_silhouettes(s[0], e[0], r, cams)
    with pytest.raises(ShapeError):
        render_silhouettes(s, e[:, :2], r, cams)
    with pytest.raises(ShapeError):
        render_silhouettes(s, e, r[:2], cams)
    with pytest.raises(TorchhandError):
        render_silhouettes(s, e, -r, cams)
    with pytest.raises(DTypeError):
        render_silhouettes(s, e, r, cams, valid=torch.ones(2, 3))
    with pytest.raises(DTypeError):
        render_silhouettes(s.long(), e.long(), r, cams)


# ------------------------------------------------------------------------------------------- noise helpers
def _random_sil(seed: int = 0, shape=(2, 3, 20, 24), p: float = 0.3) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(shape, generator=g) < p


@pytest.mark.parametrize("k", [0, 1, 2, 4])
def test_dilate_and_erode_match_max_pool(k):
    sil = _random_sil()
    x = sil.float().reshape(-1, 1, 20, 24)
    ref_d = F.max_pool2d(x, 2 * k + 1, stride=1, padding=k).reshape(sil.shape) > 0.5
    ref_e = -F.max_pool2d(-x, 2 * k + 1, stride=1, padding=k).reshape(sil.shape) > 0.5
    assert torch.equal(dilate(sil, k), ref_d)
    assert torch.equal(erode(sil, k), ref_e)
    assert dilate(sil.to(torch.uint8), k).dtype == torch.uint8
    assert torch.equal(dilate(sil.float(), k), ref_d.float())


def test_erode_dilate_properties():
    sil = _random_sil(1, p=0.6)
    assert bool((erode(sil) <= sil).all()) and bool((sil <= dilate(sil)).all())
    # opening and closing are idempotent-ish bounds: erode(dilate(x)) contains x
    assert bool((sil <= erode(dilate(sil))).all())
    with pytest.raises(TorchhandError):
        dilate(sil, -1)


def test_flip_pixels_seeded_and_fraction():
    sil = _random_sil(2, shape=(8, 64, 64))
    a = flip_pixels(sil, 0.1, torch.Generator().manual_seed(5))
    b = flip_pixels(sil, 0.1, torch.Generator().manual_seed(5))
    assert torch.equal(a, b)
    n = sil.numel()
    flipped = int((a ^ sil).sum())
    std = math.sqrt(n * 0.1 * 0.9)
    assert abs(flipped - 0.1 * n) < 5 * std  # binomial(n, 0.1) within five standard deviations
    assert torch.equal(flip_pixels(sil, 0.0, torch.Generator().manual_seed(0)), sil)
    assert torch.equal(flip_pixels(sil, 1.0, torch.Generator().manual_seed(0)), ~sil)
    with pytest.raises(TorchhandError):
        flip_pixels(sil, 1.5)
    with pytest.raises(DTypeError):
        flip_pixels(sil.float(), 0.1)


def test_drop_camera():
    sil = _random_sil(3, p=0.9)
    out = drop_camera(sil, 1)
    assert not bool(out[:, 1].any())
    assert torch.equal(out[:, [0, 2]], sil[:, [0, 2]])
    assert bool(sil[:, 1].any())  # the input is untouched
    assert not bool(drop_camera(sil, [0, 2])[:, [0, 2]].any())
    with pytest.raises(TorchhandError):
        drop_camera(sil, 3)


@pytest.mark.gpu
@pytest.mark.gpu
def test_render_cuda_matches_cpu():
    cams = _rig(3, 48)
    s, e, r = _layout(2, 5, seed=9)
    cpu = render_silhouettes(s, e, r, cams)
    gpu = render_silhouettes(s.cuda(), e.cuda(), r.cuda(), cams.to("cuda"))
    assert int((gpu.cpu() != cpu).sum()) <= 0.002 * cpu.numel()
