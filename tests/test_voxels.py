"""Tests of torchhand.observe.voxels: filling against geometry and a naive grid scan, noise functions, moments.

Tolerances (cylinder of radius r, length L, surface A = 2 pi r L + 2 pi r^2, volume V, voxel size h):

- Count. Each voxel cube is counted when its centre is inside, so only cubes cut by the surface err, each by
  at most one voxel. A flat cap lying on a lattice plane is the coherent worst case: it gains or loses half
  a layer, pi r^2 h / 2. On the curved side the cut cubes have random phases and their errors cancel; what is
  left is a sum of about 1.5 A / h^2 (cut cubes: surface over h^2 times the mean projected width 1.5 of a unit
  cube) zero-mean terms of variance <= 1/4, so sigma <= sqrt(1.5 A / h^2) / 2 voxels, and we allow 5 sigma.
  For r = 10 mm, L = 40 mm, h = 1 mm: 2.5% (caps) + 1.35% (side) = 3.9%, against a surface/voxel ratio
  A h / V of 25%.
- Centroid: one cap gaining half a layer while the other loses one moves the centroid by h / 2.
- Covariance in the cylinder frame: the axial variance L^2 / 12 changes by at most 2 h / L when each cap
  moves by h / 2; the radial variance r^2 / 4 by 2 delta / r where delta is the change of the effective
  radius, averaged over the circumference and so well below h / 2: we allow h / r. A lattice of points has
  no extra h^2 / 12 term (that would be for filled cubes); the discrete variance of n points is
  (n^2 - 1) h^2 / 12, a relative h^2 / L^2 below the continuous one, negligible here.
"""

from __future__ import annotations

import math

import pytest
import torch

from torchhand.errors import DTypeError, ShapeError, TorchhandError
from torchhand.observe.voxels import (
    add_outliers,
    cylinder_moments,
    drop_voxels,
    fill_cylinders,
    jitter,
    pad_stack,
    segment_moments,
)


def so3_exp(w: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (B, 3, 3) from axis-angle vectors (B, 3)."""
    W = torch.zeros(*w.shape[:-1], 3, 3, dtype=w.dtype)
    W[..., 0, 1], W[..., 0, 2], W[..., 1, 2] = -w[..., 2], w[..., 1], -w[..., 0]
    return torch.linalg.matrix_exp(W - W.transpose(-1, -2))


def random_cylinder(B: int, L: float, r: float, gen: torch.Generator, dtype=torch.float64):
    """B random placements of one cylinder: returns start, end (B, 1, 3), centre (B, 3), R (B, 3, 3)."""
    R = so3_exp(torch.randn(B, 3, generator=gen, dtype=dtype))
    c = torch.rand(B, 3, generator=gen, dtype=dtype) * 0.1 - 0.05
    y = R[..., 1]
    return (c - 0.5 * L * y)[:, None], (c + 0.5 * L * y)[:, None], c, R


def hand_cylinders(B: int, gen: torch.Generator, dtype=torch.float64):
    """19 finger-sized cylinders (4 palm + 5 x 3 phalanges) under B random rigid motions."""
    starts, ends, radii = [], [], []
    for i in range(4):
        x = -0.03 + 0.02 * i
        starts.append([x, 0.0, 0.0])
        ends.append([x, 0.07, 0.0])
        radii.append(0.0075)
    for f in range(5):
        x, y = -0.035 + 0.0175 * f, 0.07
        for L, r in ((0.045, 0.007), (0.028, 0.0065), (0.022, 0.006)):
            starts.append([x, y, 0.0])
            ends.append([x, y + L, 0.0])
            radii.append(r)
            y += L
    s, e = torch.tensor(starts, dtype=dtype), torch.tensor(ends, dtype=dtype)
    R = so3_exp(torch.randn(B, 3, generator=gen, dtype=dtype))
    t = torch.rand(B, 1, 3, generator=gen, dtype=dtype) * 0.2 + 0.3
    return s @ R.transpose(1, 2) + t, e @ R.transpose(1, 2) + t, torch.tensor(radii, dtype=dtype)


HAND_LABELS = torch.tensor([0, 0, 0, 0] + list(range(1, 16)))


def inside(x: torch.Tensor, s: torch.Tensor, e: torch.Tensor, r: torch.Tensor, tol: float) -> torch.Tensor:
    """(M,) bool: points x (M, 3) inside the cylinder s -> e of radius r, with a boundary tolerance."""
    ax = e - s
    L = ax.norm()
    d = ax / L
    v = x - s
    t = v @ d
    rad2 = (v * v).sum(-1) - t * t
    return (t >= -tol) & (t <= L + tol) & (rad2 <= (r + tol) ** 2)


def surface_gap(x: torch.Tensor, s: torch.Tensor, e: torch.Tensor, r: float, tol: float) -> torch.Tensor:
    """(M,) how far points x (M, 3) lie outside the tolerance-grown cylinder (negative: inside)."""
    ax = e - s
    L = ax.norm()
    v = x - s
    t = v @ (ax / L)
    rad = ((v * v).sum(-1) - t * t).clamp_min(0).sqrt()
    return torch.stack([-tol - t, t - L - tol, rad - r - tol], -1).amax(-1)


def naive_fill(s: torch.Tensor, e: torch.Tensor, r: torch.Tensor, labels: torch.Tensor, vs: float):
    """Scan every grid point of the hand's bounding box; returns {grid index: label} for one frame."""
    tol = 1e-3 * vs
    lo = torch.floor((torch.minimum(s, e).min(0).values - r.max()) / vs).long() - 2
    hi = torch.ceil((torch.maximum(s, e).max(0).values + r.max()) / vs).long() + 2
    axes = [torch.arange(int(lo[i]), int(hi[i]) + 1) for i in range(3)]
    G = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    x = G.to(s.dtype) * vs
    lab = torch.full((G.shape[0],), -1)
    for p in reversed(range(s.shape[0])):  # lowest index last, so it wins
        lab[inside(x, s[p], e[p], r[p], tol)] = labels[p]
    keep = lab >= 0
    return dict(zip(map(tuple, G[keep].tolist()), lab[keep].tolist()))


def as_dict(points, mask, labels, vs):
    idx = torch.round(points[mask] / vs).long()
    return dict(zip(map(tuple, idx.tolist()), labels[mask].tolist()))


def assert_packed(points, mask, labels):
    n = mask.sum(1)
    ar = torch.arange(mask.shape[1])
    assert torch.equal(mask, ar[None] < n[:, None]), "valid entries must come first"
    assert (points[~mask] == 0).all()
    assert (labels[~mask] == -1).all()
    assert mask.shape[1] == (int(n.max()) if n.numel() else 0)


# ------------------------------------------------------------------------------------------ fill


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_fill_shapes_and_dtypes(dtype):
    g = torch.Generator().manual_seed(0)
    s, e, r = hand_cylinders(3, g, dtype)
    points, mask, labels = fill_cylinders(s, e, r, HAND_LABELS)
    B, N, _ = points.shape
    assert B == 3 and points.dtype == dtype and mask.dtype == torch.bool and labels.dtype == torch.long
    assert mask.shape == labels.shape == (B, N)
    assert_packed(points, mask, labels)
    # ~19 finger-sized cylinders at 3 mm: about 4,000 voxels per hand.
    assert 3000 < int(mask.sum(1).min()) and int(mask.sum(1).max()) < 6000
    # Centres lie on the world grid.
    k = points[mask] / 0.003
    assert torch.allclose(k, torch.round(k), atol=1e-3)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_fill_matches_naive_grid_scan(dtype):
    g = torch.Generator().manual_seed(1)
    s, e, r = hand_cylinders(2, g, dtype)
    labels = torch.arange(19)
    for vs in (0.003, 0.002):
        points, mask, lab = fill_cylinders(s, e, r, labels, voxel_size=vs)
        for b in range(2):
            got = as_dict(points[b], mask[b], lab[b], vs)
            want = naive_fill(s[b], e[b], r, labels, vs)
            if dtype == torch.float64:
                assert got == want
                continue
            # float32: the two computations round differently, so a centre within float32 resolution of
            # the (tolerance-grown) surface may go either way; nothing else may differ.
            differ = set(got) ^ set(want)
            assert len(differ) <= 1e-3 * len(want)
            assert all(got[k] == want[k] for k in set(got) & set(want))
            if differ:
                x = torch.tensor(sorted(differ), dtype=torch.float64) * vs
                gaps = [surface_gap(x, s[b, p].double(), e[b, p].double(), float(r[p]), 1e-3 * vs) for p in range(19)]
                assert (torch.stack(gaps, 1).abs().amin(1) < 1e-6).all()


def test_labels_are_first_containing_cylinder():
    g = torch.Generator().manual_seed(2)
    s, e, r = hand_cylinders(2, g)
    points, mask, labels = fill_cylinders(s, e, r, torch.arange(19))
    tol = 1e-3 * 0.003
    for b in range(2):
        x, lab = points[b][mask[b]], labels[b][mask[b]]
        ins = torch.stack([inside(x, s[b, p], e[b, p], r[p], tol) for p in range(19)], 1)  # (M, P)
        assert ins[torch.arange(len(lab)), lab].all(), "every voxel lies inside its labelled cylinder"
        first = ins.long().argmax(1)
        assert torch.equal(first, lab), "and no lower-index cylinder contains it"
    # Shared labels map through the cylinder -> label table.
    _, m2, l2 = fill_cylinders(s, e, r, HAND_LABELS)
    assert torch.equal(m2, mask)
    assert torch.equal(l2[m2], HAND_LABELS[labels[mask]])


def test_overlapping_cylinders_are_deduplicated():
    vs = 0.001
    r = torch.tensor([0.006, 0.006])
    ax = torch.tensor([0.3, 0.5, 0.2], dtype=torch.float64)
    ax = ax / ax.norm()
    c0 = torch.tensor([0.0123, -0.0071, 0.0042], dtype=torch.float64)
    s = torch.stack([c0, c0 + 0.02 * ax])[None]  # segments [0, 30] mm and [20, 50] mm on one axis
    e = torch.stack([c0 + 0.03 * ax, c0 + 0.05 * ax])[None]
    p, m, lab = fill_cylinders(s, e, r, torch.tensor([5, 7]), voxel_size=vs)
    union = fill_cylinders(c0.view(1, 1, 3), (c0 + 0.05 * ax).view(1, 1, 3), r[:1], torch.tensor([0]), vs)
    assert as_dict(p[0], m[0], torch.zeros_like(lab[0]), vs) == as_dict(*[t[0] for t in union], vs)
    idx = torch.round(p[0][m[0]] / vs).long()
    assert len(set(map(tuple, idx.tolist()))) == len(idx), "each voxel appears once"
    t = (p[0][m[0]] - c0) @ ax
    labels = lab[0][m[0]]
    assert (labels[t <= 0.03 - 1e-6] == 5).all() and (labels[t > 0.03 + 1e-6] == 7).all()
    # Swapping the order gives the overlap to the new first cylinder.
    p2, m2, lab2 = fill_cylinders(s.flip(1), e.flip(1), r, torch.tensor([7, 5]), voxel_size=vs)
    t2 = (p2[0][m2[0]] - c0) @ ax
    assert (lab2[0][m2[0]][t2 >= 0.02 + 1e-6] == 7).all()
    # A duplicated cylinder adds nothing.
    pd, md, ld = fill_cylinders(
        s[:, :1].repeat(1, 3, 1), e[:, :1].repeat(1, 3, 1), r[:1].repeat(3), torch.tensor([1, 2, 3]), vs
    )
    single = fill_cylinders(s[:, :1], e[:, :1], r[:1], torch.tensor([1]), vs)
    assert torch.equal(pd, single[0]) and torch.equal(ld, single[2])


def test_batched_equals_loop_of_singles_and_chunking():
    g = torch.Generator().manual_seed(3)
    s, e, r = hand_cylinders(5, g, torch.float32)
    rb = r.to(torch.float32) * (1 + 0.1 * torch.rand(5, 19, generator=g))  # per-frame radii (B, P)
    points, mask, labels = fill_cylinders(s, e, rb, HAND_LABELS)
    for b in range(5):
        pb, mb, lb = fill_cylinders(s[b : b + 1], e[b : b + 1], rb[b], HAND_LABELS)
        n = int(mb.sum())
        assert torch.equal(points[b, :n], pb[0]) and torch.equal(labels[b, :n], lb[0])
        assert int(mask[b].sum()) == n
    small = fill_cylinders(s, e, rb, HAND_LABELS, chunk_size=97)
    for a, c in zip((points, mask, labels), small):
        assert torch.equal(a, c)


def test_valid_mask_and_empty_output():
    g = torch.Generator().manual_seed(4)
    s, e, r = hand_cylinders(2, g)
    valid = torch.ones(2, 19, dtype=torch.bool)
    valid[0, 4:7] = False  # frame 0 lacks the thumb
    p, m, lab = fill_cylinders(s, e, r, HAND_LABELS, valid=valid)
    keep = valid[0]
    p0, m0, l0 = fill_cylinders(s[:1, keep], e[:1, keep], r[keep], HAND_LABELS[keep])
    n0 = int(m0.sum())
    assert torch.equal(p[0, :n0], p0[0]) and torch.equal(lab[0, :n0], l0[0]) and int(m[0].sum()) == n0
    none = torch.zeros(19, dtype=torch.bool)
    p, m, lab = fill_cylinders(s, e, r, HAND_LABELS, valid=none)
    assert p.shape == (2, 0, 3) and m.shape == (2, 0) and lab.shape == (2, 0)
    # Zero-length cylinders hold nothing.
    p, m, lab = fill_cylinders(s, s, r, HAND_LABELS)
    assert m.shape[1] == 0


def test_fill_rejects_bad_input():
    s = torch.zeros(2, 3, 3)
    e = torch.ones(2, 3, 3)
    r = torch.full((3,), 0.01)
    lab = torch.arange(3)
    with pytest.raises(ShapeError, match="end"):
        fill_cylinders(s, e[:, :2], r, lab)
    with pytest.raises(ShapeError, match="radius"):
        fill_cylinders(s, e, r[:2], lab)
    with pytest.raises(DTypeError, match="labels"):
        fill_cylinders(s, e, r, lab.float())
    with pytest.raises(DTypeError, match="start"):
        fill_cylinders(s.long(), e, r, lab)
    with pytest.raises(TorchhandError, match="voxel_size"):
        fill_cylinders(s, e, r, lab, voxel_size=0.0)
    with pytest.raises(TorchhandError, match="radius"):
        fill_cylinders(s, e, -r, lab)


def test_count_centroid_covariance_match_cylinder():
    r, L, h = 0.010, 0.040, 0.001
    V = math.pi * r * r * L
    A = 2 * math.pi * r * L + 2 * math.pi * r * r
    tol_count = (math.pi * r * r * h + 5 * math.sqrt(1.5 * A / h**2) / 2 * h**3) / V
    g = torch.Generator().manual_seed(5)
    B = 32
    s, e, c, R = random_cylinder(B, L, r, g)
    p, m, lab = fill_cylinders(s, e, torch.tensor([r], dtype=torch.float64), torch.tensor([0]), voxel_size=h)
    n, mu, cov = segment_moments(p, m, lab, 1)
    rel = (n[:, 0].double() * h**3 - V) / V
    assert rel.abs().max() <= tol_count
    assert rel.mean().abs() <= tol_count / 4  # unbiased over random placements
    assert ((mu[:, 0] - c).norm(dim=-1) <= h / 2).all()
    own = R.transpose(1, 2) @ cov[:, 0] @ R  # covariance in the cylinder's frame (axis along y)
    diag = cylinder_moments(torch.tensor(L, dtype=torch.float64), torch.tensor(r, dtype=torch.float64))
    got = torch.diagonal(own, dim1=-2, dim2=-1)
    assert ((got[:, 1] - diag[1]).abs() / diag[1] <= 2 * h / L).all()
    assert ((got[:, [0, 2]] - diag[[0, 2]]).abs() / diag[0] <= h / r).all()
    off = own - torch.diag_embed(got)
    assert (off.abs() <= h / r * diag[0]).all()
    # Averaged over placements the phase errors cancel: a few percent becomes well under one.
    ev = torch.linalg.eigvalsh(cov[:, 0]).mean(0)
    want = torch.stack([diag[0], diag[2], diag[1]])
    assert ((ev - want).abs() / want).max() < 0.01


def test_axis_aligned_cylinder_known_count():
    """Caps on lattice planes (the worst case above): L/h + 1 layers of the lattice disc of radius r/h."""
    r, L, h = 0.010, 0.040, 0.001
    k = torch.arange(-10, 11)
    disc = int(((k[:, None] ** 2 + k[None] ** 2) <= 100).sum())  # Gauss circle problem, r = 10 h
    s = torch.tensor([[[0.0, 0.0, 0.0]]], dtype=torch.float64)
    e = torch.tensor([[[0.0, L, 0.0]]], dtype=torch.float64)
    p, m, lab = fill_cylinders(s, e, torch.tensor([r], dtype=torch.float64), torch.tensor([0]), voxel_size=h)
    assert int(m.sum()) == 41 * disc
    V = math.pi * r * r * L
    A = 2 * math.pi * r * L + 2 * math.pi * r * r
    assert abs(int(m.sum()) * h**3 - V) / V <= (math.pi * r * r * h + 5 * math.sqrt(1.5 * A / h**2) / 2 * h**3) / V


def test_count_error_shrinks_with_voxel_size():
    r, L = 0.008, 0.030
    V = math.pi * r * r * L
    g = torch.Generator().manual_seed(6)
    s, e, _, _ = random_cylinder(16, L, r, g)
    errs = []
    for h in (0.003, 0.0015):
        _, m, _ = fill_cylinders(s, e, torch.tensor([r], dtype=torch.float64), torch.tensor([0]), voxel_size=h)
        errs.append(((m.sum(1).double() * h**3 - V) / V).abs().mean())
    assert errs[1] < errs[0]


@pytest.mark.gpu
@pytest.mark.gpu
def test_fill_cuda_matches_cpu():
    g = torch.Generator().manual_seed(7)
    s, e, r = hand_cylinders(4, g, torch.float64)
    cpu = fill_cylinders(s, e, r, HAND_LABELS)
    gpu = fill_cylinders(s.cuda(), e.cuda(), r.cuda(), HAND_LABELS.cuda())
    assert gpu[0].device.type == "cuda" and gpu[0].dtype == torch.float64
    for a, b in zip(cpu, gpu):
        assert torch.equal(a, b.cpu())
    # float32 rounds differently on the GPU (fused multiply-add): only centres within round-off of a
    # surface may differ.
    s, e, r = s.float(), e.float(), r.float()
    cpu = fill_cylinders(s, e, r, HAND_LABELS)
    gpu = [t.cpu() for t in fill_cylinders(s.cuda(), e.cuda(), r.cuda(), HAND_LABELS.cuda())]
    for b in range(4):
        a, c = as_dict(*[t[b] for t in cpu], 0.003), as_dict(*[t[b] for t in gpu], 0.003)
        assert len(set(a) ^ set(c)) <= 1e-3 * len(a)


# ------------------------------------------------------------------------------------------ noise


@pytest.fixture
def hands():
    g = torch.Generator().manual_seed(8)
    s, e, r = hand_cylinders(3, g, torch.float32)
    valid = torch.ones(3, 19, dtype=torch.bool)
    valid[1, 10:] = False  # frames of different size
    return fill_cylinders(s, e, r, HAND_LABELS, valid=valid)


def test_jitter(hands):
    points, mask, labels = hands
    sigma = 0.002
    p, m, lab = jitter(points, mask, labels, sigma, generator=torch.Generator().manual_seed(0))
    assert torch.equal(m, mask) and torch.equal(lab, labels)
    assert_packed(p, m, lab)
    d = (p - points)[mask]
    assert abs(float(d.std()) / sigma - 1) < 0.05 and abs(float(d.mean())) < 0.1 * sigma
    again = jitter(points, mask, labels, sigma, generator=torch.Generator().manual_seed(0))[0]
    other = jitter(points, mask, labels, sigma, generator=torch.Generator().manual_seed(1))[0]
    assert torch.equal(p, again) and not torch.equal(p, other)
    assert torch.equal(jitter(points, mask, labels, 0.0)[0], points)


def test_add_outliers(hands):
    points, mask, labels = hands
    n = mask.sum(1)
    margin = 0.01
    p, m, lab = add_outliers(points, mask, labels, 0.1, margin=margin, generator=torch.Generator().manual_seed(0))
    assert_packed(p, m, lab)
    extra = torch.floor(n.double() * 0.1 + 0.5).long()
    assert torch.equal(m.sum(1), n + extra)
    for b in range(3):
        nb = int(n[b])
        assert torch.equal(p[b, :nb], points[b, :nb]) and torch.equal(lab[b, :nb], labels[b, :nb])
        out = p[b, nb : nb + int(extra[b])]
        assert (lab[b, nb : nb + int(extra[b])] == -1).all()
        lo = points[b, :nb].amin(0) - margin
        hi = points[b, :nb].amax(0) + margin
        assert ((out >= lo) & (out <= hi)).all()
        assert (out.amax(0) - out.amin(0) > 0.5 * (hi - lo)).all(), "spread over the box"
    box = (torch.tensor([0.0, 0.0, 0.0]), torch.tensor([0.01, 0.02, 0.03]))
    p, m, lab = add_outliers(points, mask, labels, 0.5, box=box, generator=torch.Generator().manual_seed(0))
    out = p[m & (lab == -1)]
    assert ((out >= box[0]) & (out <= box[1])).all()
    assert torch.equal(add_outliers(points, mask, labels, 0.0)[1], mask)


def test_drop_voxels_random(hands):
    points, mask, labels = hands
    n = mask.sum(1)
    p, m, lab = drop_voxels(points, mask, labels, 0.3, mode="random", generator=torch.Generator().manual_seed(0))
    assert_packed(p, m, lab)
    kept = m.sum(1).double()
    sd = torch.sqrt(n.double() * 0.3 * 0.7)
    assert ((kept - 0.7 * n).abs() <= 5 * sd).all()
    for b in range(3):
        orig = as_dict(points[b], mask[b], labels[b], 0.003)
        now = as_dict(p[b], m[b], lab[b], 0.003)
        assert all(orig[k] == v for k, v in now.items()), "kept voxels keep their labels"


def test_drop_voxels_region(hands):
    points, mask, labels = hands
    n = mask.sum(1)
    p, m, lab = drop_voxels(points, mask, labels, 0.1, generator=torch.Generator().manual_seed(0))
    assert_packed(p, m, lab)
    target = torch.floor(n.double() * 0.1 + 0.5).long()
    removed = n - m.sum(1)
    assert (removed >= target).all() and (removed <= target + 0.01 * n).all()
    for b in range(3):
        orig, now = as_dict(points[b], mask[b], labels[b], 0.003), as_dict(p[b], m[b], lab[b], 0.003)
        assert all(orig[k] == v for k, v in now.items())
        keys = set(now)
        gone = torch.tensor([k for k in orig if k not in keys], dtype=torch.float32)
        stay = torch.tensor(list(keys), dtype=torch.float32)
        # The removed voxels form a ball: around one of them, all removed are nearer than all kept.
        d_gone = torch.cdist(gone, gone).amax(1)
        d_stay = torch.cdist(gone, stay).amin(1)
        assert bool((d_gone <= d_stay + 1e-4).any())
    # With a radius, balls are cut until the fraction is reached.
    p, m, lab = drop_voxels(points, mask, labels, 0.2, radius=0.01, generator=torch.Generator().manual_seed(1))
    assert_packed(p, m, lab)
    removed = n - m.sum(1)
    assert (removed >= torch.floor(n.double() * 0.2 + 0.5).long()).all() and (removed < 0.5 * n).all()


def test_noise_rejects_bad_options(hands):
    points, mask, labels = hands
    with pytest.raises(TorchhandError, match="fraction"):
        drop_voxels(points, mask, labels, 1.5)
    with pytest.raises(TorchhandError, match="mode"):
        drop_voxels(points, mask, labels, 0.1, mode="holes")
    with pytest.raises(TorchhandError, match="sigma"):
        jitter(points, mask, labels, -1.0)
    with pytest.raises(DTypeError, match="mask"):
        add_outliers(points, mask.long(), labels, 0.1)
    with pytest.raises(ShapeError, match="labels"):
        add_outliers(points, mask, labels[:, :-1], 0.1)


# ---------------------------------------------------------------------------------------- moments


def test_segment_moments_against_loop():
    g = torch.Generator().manual_seed(9)
    B, N, K = 3, 50, 4
    points = torch.randn(B, N, 3, generator=g, dtype=torch.float64)
    mask = torch.rand(B, N, generator=g) > 0.2
    labels = torch.randint(-1, K, (B, N), generator=g)
    labels[0][labels[0] == 2] = 3  # segment 2 empty in frame 0
    counts, means, covs = segment_moments(points, mask, labels, K)
    assert counts.shape == (B, K) and means.shape == (B, K, 3) and covs.shape == (B, K, 3, 3)
    for b in range(B):
        for k in range(K):
            x = points[b][mask[b] & (labels[b] == k)]
            assert int(counts[b, k]) == len(x)
            if len(x) == 0:
                assert (means[b, k] == 0).all() and (covs[b, k] == 0).all()
                continue
            mu = x.mean(0)
            assert torch.allclose(means[b, k], mu)
            assert torch.allclose(covs[b, k], (x - mu).T @ (x - mu) / len(x))


def test_cylinder_moments():
    L = torch.tensor([0.04, 0.02], dtype=torch.float64)
    r = torch.tensor([0.01, 0.005], dtype=torch.float64)
    d = cylinder_moments(L, r)
    assert d.shape == (2, 3) and d.dtype == torch.float64
    assert torch.allclose(d, torch.stack([r**2 / 4, L**2 / 12, r**2 / 4], -1))
    assert torch.allclose(cylinder_moments(0.04, 0.01), d[0].float())


# ------------------------------------------------------------------------------------------ pad_stack
def naive_pad(xs, value, ragged):
    """Reference: fill a full tensor element by element."""
    sizes = [max(x.shape[d] for x in xs) for d in range(ragged)]
    out = torch.full((len(xs), *sizes, *xs[0].shape[ragged:]), value, dtype=xs[0].dtype)
    for i, x in enumerate(xs):
        for idx in torch.cartesian_prod(*[torch.arange(n) for n in x.shape[:ragged]]).reshape(-1, ragged):
            out[(i, *idx.tolist())] = x[tuple(idx.tolist())]
    return out


def test_frames_and_sequences_match_a_naive_fill():
    g = torch.Generator().manual_seed(0)
    frames = [torch.randn(n, 3, generator=g) for n in (4, 0, 7, 2)]
    out = pad_stack(frames, 0.0)
    assert out.shape == (4, 7, 3)
    assert torch.equal(out, naive_pad(frames, 0.0, 1))
    masks = [torch.ones(n, dtype=torch.bool) for n in (4, 0, 7, 2)]
    m = pad_stack(masks, False)
    assert m.dtype == torch.bool and m.sum(1).tolist() == [4, 0, 7, 2]
    seqs = [torch.randn(t, n, 3, generator=g, dtype=torch.float64) for t, n in ((3, 5), (1, 8), (2, 2))]
    out = pad_stack(seqs, -1.0, ragged=2)
    assert out.shape == (3, 3, 8, 3) and out.dtype == torch.float64
    assert torch.equal(out, naive_pad(seqs, -1.0, 2))


def test_min_size_and_a_single_tensor():
    x = torch.zeros(2, 0, 3)
    out = pad_stack([x], 0.0, ragged=2, min_size=(0, 1))
    assert out.shape == (1, 2, 1, 3)
    y = torch.arange(6.0).reshape(2, 3)
    assert torch.equal(pad_stack([y])[0], y)


def test_rejects_mismatched_inputs():
    with pytest.raises(ShapeError, match="at least one"):
        pad_stack([])
    with pytest.raises(ShapeError, match="only the first 1 dim"):
        pad_stack([torch.zeros(2, 3), torch.zeros(2, 2)])
    with pytest.raises(ShapeError, match="tensor 1"):
        pad_stack([torch.zeros(2, 3), torch.zeros(2)])


def test_jitter_and_outliers_take_one_value_per_frame():
    from torchhand.observe.voxels import add_outliers, jitter

    pts = torch.zeros(3, 100, 3, dtype=torch.float64)
    mask = torch.ones(3, 100, dtype=torch.bool)
    lab = torch.zeros(3, 100, dtype=torch.long)
    g = torch.Generator().manual_seed(0)
    p, _, _ = jitter(pts, mask, lab, torch.tensor([0.0, 0.001, 0.01]), generator=g)
    std = p.flatten(1).std(1)
    assert std[0] == 0 and 0.0005 < std[1] < 0.002 and 0.005 < std[2] < 0.02
    _, m, lab2 = add_outliers(pts + torch.rand(3, 100, 3, generator=g), mask, lab, torch.tensor([0.0, 0.1, 0.5]))
    assert (lab2 == -1).logical_and(m).sum(1).tolist() == [0, 10, 50]
    with pytest.raises(TorchhandError):
        jitter(pts, mask, lab, torch.tensor([0.0, -1.0, 0.0]))
    with pytest.raises(ShapeError):
        add_outliers(pts, mask, lab, torch.tensor([0.1, 0.2]))


def test_fill_in_groups_of_frames_gives_the_same_voxels(monkeypatch):
    # a batch whose boxes exceed the dense array's budget is filled in groups of frames: same output
    import torchhand.observe.voxels as voxels_module

    g = torch.Generator().manual_seed(3)
    start = torch.rand(7, 4, 3, generator=g) * 0.3
    end = start + 0.03 * torch.rand(7, 4, 3, generator=g)
    radius = 0.006 * torch.rand(7, 4, generator=g)
    valid = torch.rand(7, 4, generator=g) > 0.2
    whole = fill_cylinders(start, end, radius, torch.arange(4), 0.003, valid=valid)
    monkeypatch.setattr(voxels_module, "_DENSE_LIMIT", 3000)
    grouped = fill_cylinders(start, end, radius, torch.arange(4), 0.003, valid=valid)
    assert all(torch.equal(a, b) for a, b in zip(whole, grouped))
    assert whole[1].sum() > 0
