import math

import pytest
import torch

from torchhand import TorchhandError, so3
from torchhand.hand import HandModel, PosePrior
from torchhand.hand.prior import (
    DIP_PER_PIP,
    MODES,
    OVERLAP_TOLERANCE,
    cone_rotations,
    digit_pairs,
    overlap,
    sample,
    segment_distance,
    uniform_rotations,
)
from torchhand.layout import JOINT_NAMES, JOINTS, NUM_PALM, PALM_R, PALM_T

FINGERS = ("index", "middle", "ring", "little")


def _col(name: str) -> int:
    return NUM_PALM + JOINT_NAMES.index(name)


@pytest.fixture(scope="module")
def prior64(model64):
    return PosePrior(model64)


@pytest.fixture(scope="module")
def samples(prior64):
    poses, info = prior64.sample(3000, torch.Generator().manual_seed(0), return_info=True)
    return poses, info


# ---------------------------------------------------------------------------------------------- geometry
def _naive_distance(p0, p1, q0, q1, k=401):
    s = torch.linspace(0, 1, k, dtype=p0.dtype)
    a = p0[..., None, :] + s[:, None] * (p1 - p0)[..., None, :]  # (..., k, 3)
    b = q0[..., None, :] + s[:, None] * (q1 - q0)[..., None, :]
    return torch.cdist(a, b).flatten(-2).amin(-1)


def test_segment_distance_known_answers():
    z = torch.zeros(3, dtype=torch.float64)
    x, y, up = torch.eye(3, dtype=torch.float64)
    # crossing at a right angle one unit apart
    assert segment_distance(-x, x, up - y, up + y).item() == pytest.approx(1.0)
    # parallel, overlapping in extent
    assert segment_distance(z, x, y, y + x).item() == pytest.approx(1.0)
    # collinear, apart: endpoint to endpoint
    assert segment_distance(z, x, 3 * x, 4 * x).item() == pytest.approx(2.0)
    # a point (degenerate segment) against a segment
    assert segment_distance(y, y, -x, x).item() == pytest.approx(1.0)


def test_segment_distance_matches_dense_sampling():
    g = torch.Generator().manual_seed(3)
    p = torch.randn(200, 4, 3, generator=g, dtype=torch.float64)
    fast = segment_distance(p[:, 0], p[:, 1], p[:, 2], p[:, 3])
    slow = _naive_distance(p[:, 0], p[:, 1], p[:, 2], p[:, 3])
    assert bool((fast <= slow + 1e-12).all())
    assert torch.allclose(fast, slow, atol=2e-3)


def test_digit_pairs_leave_out_palm_and_same_digit(model64):
    a, b = digit_pairs(model64)
    seg = model64.cylinder_segment
    assert bool((seg[a] > 0).all() and (seg[b] > 0).all())
    assert bool(((seg[a] - 1) // 3 != (seg[b] - 1) // 3).all())
    pairs = set(zip(seg[a].tolist(), seg[b].tolist()))
    assert (1, 4) not in pairs and (4, 1) not in pairs and (4, 7) in pairs  # thumb metacarpal / index proximal


def test_overlap_of_rest_and_modes_is_zero(model64, prior64):
    assert overlap(model64, model64.rest_pose(1)).item() == 0.0
    assert bool((overlap(model64, prior64.mode_poses()) == 0).all())


def test_overlap_detects_a_constructed_interpenetration(model64):
    pose = model64.rest_pose()
    pose[_col("index_mcp_abd")] = -0.349  # index turned towards the middle finger
    pose[_col("middle_mcp_abd")] = 0.262  # middle turned towards the index
    pose[_col("index_mcp_flex")] = 0.3
    depth = overlap(model64, pose)
    assert depth.item() > 0.005
    start, end, radius, _ = model64.cylinders(pose)
    a, b = digit_pairs(model64)
    by_hand = (radius[a] + radius[b] - _naive_distance(start[a], end[a], start[b], end[b])).max()
    assert depth.item() == pytest.approx(by_hand.item(), abs=2e-4)


def test_overlap_batched_equals_singles(model64):
    poses = model64.random_pose(2, 3, generator=torch.Generator().manual_seed(1))
    batched = overlap(model64, poses)
    assert batched.shape == (2, 3)
    singles = torch.stack([overlap(model64, p) for p in poses.reshape(6, -1)]).reshape(2, 3)
    assert torch.allclose(batched, singles)


# ---------------------------------------------------------------------------------------------- sampling
def test_seeded_reproducibility(prior64):
    a = prior64.sample(64, torch.Generator().manual_seed(5))
    b = prior64.sample(64, torch.Generator().manual_seed(5))
    c = prior64.sample(64, torch.Generator().manual_seed(6))
    assert torch.equal(a, b) and not torch.equal(a, c)
    assert torch.equal(sample(prior64.model, 64, torch.Generator().manual_seed(5)), a)


def test_shapes_dtypes_devices_follow_the_model(device, dtype):
    model = HandModel(dtype=dtype).to(device)
    prior = PosePrior(model)
    poses, info = prior.sample(16, torch.Generator().manual_seed(0), return_info=True)
    assert poses.shape == (16, 27) and poses.dtype == dtype and poses.device.type == device.type
    assert info.bad.shape == info.modes.shape == (16,) and info.bad.device.type == device.type
    e = prior.energy(poses)
    assert e.shape == (16,) and e.dtype == dtype and e.device.type == device.type
    assert overlap(model, poses).shape == (16,)
    assert prior.sample(0).shape == (0, 27)


def test_samples_within_limits_without_overlap(model64, samples):
    poses, info = samples
    assert bool(((poses >= model64.lower) & (poses <= model64.upper)).all())
    assert info.remaining == 0 and not bool(info.bad.any())
    assert bool((overlap(model64, poses) <= OVERLAP_TOLERANCE).all())
    assert info.rejected > 0 and 0 < info.rejection_rate < 0.5
    assert torch.equal(poses[:, PALM_T], torch.zeros_like(poses[:, PALM_T]))
    assert set(info.modes.tolist()) == set(range(len(MODES)))  # every mode drawn


def test_rejection_count_matches_a_single_round(model64, prior64):
    poses, info = prior64.sample(500, torch.Generator().manual_seed(2), max_rounds=1, return_info=True)
    bad = overlap(model64, poses) > OVERLAP_TOLERANCE
    assert info.rounds == 1 and info.rejected == 0
    assert info.remaining == int(bad.sum()) > 0 and torch.equal(info.bad, bad)


def test_dip_follows_pip_and_neighbours_correlate(samples):
    poses, _ = samples
    for f in FINGERS:
        ratio = poses[:, _col(f"{f}_dip")].mean() / poses[:, _col(f"{f}_pip")].mean()
        assert ratio.item() == pytest.approx(DIP_PER_PIP, abs=0.05)
    for f, g in zip(FINGERS[:-1], FINGERS[1:]):
        x = torch.stack([poses[:, _col(f"{f}_pip")], poses[:, _col(f"{g}_pip")]])
        assert torch.corrcoef(x)[0, 1].item() > 0.5


def test_orientation_uniform_over_so3(samples):
    R = so3.exp(samples[0][:, PALM_R])
    assert R.mean(0).abs().max().item() < 0.06
    theta = so3.rotation_angle(R).sort().values
    n = theta.numel()
    cdf = (theta - torch.sin(theta)) / math.pi  # of the density (1 - cos theta) / pi
    empirical = torch.arange(1, n + 1, dtype=theta.dtype) / n
    assert (cdf - empirical).abs().max().item() < 1.63 / math.sqrt(n)  # Kolmogorov-Smirnov at 1%
    assert bool((uniform_rotations(5, torch.Generator().manual_seed(0)).norm(dim=-1) <= math.pi + 1e-9).all())


def test_cone_stays_in_the_cone(prior64):
    centre = torch.tensor([0.3, -1.0, 0.5], dtype=torch.float64)
    alpha = 0.4
    poses = prior64.sample(500, torch.Generator().manual_seed(4), orientation=alpha, centre=centre)
    rel = so3.exp(centre).T @ so3.exp(poses[:, PALM_R])
    angle = so3.rotation_angle(rel)
    assert angle.max().item() <= alpha + 1e-6 and angle.max().item() > 0.9 * alpha
    # the angle's distribution within the ball: CDF (t - sin t) / (a - sin a)
    t = angle.sort().values
    cdf = (t - torch.sin(t)) / (alpha - math.sin(alpha))
    assert (cdf - torch.arange(1, 501, dtype=t.dtype) / 500).abs().max().item() < 1.63 / math.sqrt(500)
    omega = cone_rotations(3, 0.0, generator=torch.Generator().manual_seed(0))
    assert torch.equal(omega, torch.zeros(3, 3, dtype=torch.float64))


def test_fixed_orientation_and_translation(prior64):
    c = torch.tensor([0.1, 0.2, 0.3], dtype=torch.float64)
    t = torch.tensor([0.0, 0.05, 0.4], dtype=torch.float64)
    poses = prior64.sample(8, torch.Generator().manual_seed(0), orientation="fixed", centre=c, translation=t)
    assert torch.equal(poses[:, PALM_R], c.expand(8, 3)) and torch.equal(poses[:, PALM_T], t.expand(8, 3))


@pytest.mark.parametrize(
    "kwargs", [{"n": -1}, {"n": 2.5}, {"orientation": "sideways"}, {"orientation": -0.1}, {"max_rounds": 0}]
)
def test_bad_arguments_raise(prior64, kwargs):
    args = {"n": 4, **kwargs}
    with pytest.raises(TorchhandError):
        prior64.sample(**args)


# ---------------------------------------------------------------------------------------------- energy
def test_energy_lower_at_modes_than_uniform(model64, prior64):
    at_modes = prior64.energy(prior64.mode_poses())
    uniform = prior64.energy(model64.random_pose(500, generator=torch.Generator().manual_seed(0)))
    assert at_modes.max().item() < uniform.median().item()
    assert torch.allclose(prior64.log_prob(prior64.mode_poses()), -at_modes)


def test_energy_penalises_beyond_limits(model64, prior64):
    pose = prior64.mode_poses()[1]
    out = pose.clone()
    out[_col("index_pip")] = model64.upper[_col("index_pip")] + 0.1
    inside = pose.clone()
    inside[_col("index_pip")] = model64.upper[_col("index_pip")]
    assert prior64.energy(out).item() > prior64.energy(inside).item() + 10.0


def test_energy_is_a_normalised_mixture(prior64):
    # inside the limits the energy is -log of the mixture density: check against torch.distributions
    pose = prior64.sample(20, torch.Generator().manual_seed(7))
    comps = torch.distributions.MultivariateNormal(prior64.means, scale_tril=prior64.scale_tril)
    mix = torch.distributions.MixtureSameFamily(torch.distributions.Categorical(prior64.weights), comps)
    assert torch.allclose(prior64.energy(pose), -mix.log_prob(pose[:, JOINTS]), atol=1e-9)


def test_energy_gradcheck(model64, prior64):
    pose = model64.random_pose(3, generator=torch.Generator().manual_seed(0))
    pose[0, _col("index_pip")] = -0.05  # beyond a limit: the soft penalty
    pose.requires_grad_(True)
    assert torch.autograd.gradcheck(prior64.energy, (pose,))


def test_prior_spread_is_checked(model64):
    with pytest.raises(TorchhandError):
        PosePrior(model64, spread=0.0)


def test_energy_leading_dims_and_dtypes(model64, prior64):
    pose = prior64.sample(6, torch.Generator().manual_seed(8))
    e = prior64.energy(pose.reshape(2, 3, 27))
    assert e.shape == (2, 3) and torch.allclose(e.reshape(6), prior64.energy(pose))
    e32 = prior64.energy(pose.float())
    assert e32.dtype == torch.float32 and torch.allclose(e32.double(), prior64.energy(pose), rtol=1e-4, atol=1e-3)


def test_left_hand_is_the_mirror(model64):
    left = HandModel(side="left", dtype=torch.float64)
    poses = model64.random_pose(64, generator=torch.Generator().manual_seed(9))
    assert torch.allclose(overlap(left, poses), overlap(model64, poses), atol=1e-12)
    prior = PosePrior(left)
    assert bool((overlap(left, prior.mode_poses()) == 0).all())
    assert bool((overlap(left, prior.sample(200, torch.Generator().manual_seed(0))) <= OVERLAP_TOLERANCE).all())
