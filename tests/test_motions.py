import math

import numpy as np
import pytest
import torch

from torchhand import DTypeError, HandModel, NonFiniteError, ShapeError, TorchhandError, so3
from torchhand.hand.motions import (
    ABDUCTION_JOINTS,
    DIGIT_JOINTS,
    FLEXION_JOINTS,
    NAMED_POSES,
    fist_closing,
    from_array,
    named_pose,
    random_motion,
    static,
    wave,
    wave_moving_digit,
)
from torchhand.layout import DIGITS, JOINT_NAMES

TIPS = (4, 8, 12, 16, 20)  # thumb, index, middle, ring, little tips in keypoint order


@pytest.fixture(scope="module")
def left64():
    return HandModel(side="left", dtype=torch.float64)


def assert_in_limits(model, poses):
    assert bool(((poses >= model.lower) & (poses <= model.upper)).all())


# ---------------------------------------------------------------------------------------------- tables
def test_joint_tables_partition_the_joints():
    every = sorted(j for d in DIGITS for j in DIGIT_JOINTS[d])
    assert every == list(range(6, 27))
    for d in DIGITS:
        assert sorted(FLEXION_JOINTS[d] + ABDUCTION_JOINTS[d]) == DIGIT_JOINTS[d]
        assert all(JOINT_NAMES[j - 6].startswith(d + "_") for j in DIGIT_JOINTS[d])
        assert all("abd" in JOINT_NAMES[j - 6] for j in ABDUCTION_JOINTS[d])
        assert len(FLEXION_JOINTS[d]) == 3
    assert [JOINT_NAMES[j - 6] for j in FLEXION_JOINTS["thumb"]] == ["thumb_cmc_flex", "thumb_mcp_flex", "thumb_ip"]
    assert [JOINT_NAMES[j - 6] for j in FLEXION_JOINTS["ring"]] == ["ring_mcp_flex", "ring_pip", "ring_dip"]


# ---------------------------------------------------------------------------------------------- every motion
def test_every_motion_shape_dtype_device_limits(device, dtype):
    model = HandModel(dtype=dtype).to(device)
    motions = [wave(model), wave(model, 23, amplitude=3.0), random_motion(model, 40, seed=0)]
    motions += [static(model, n, 7) for n in NAMED_POSES] + [fist_closing(model)]
    motions += [from_array(model, np.random.default_rng(0).normal(0.0, 2.0, (5, 27)))]
    for poses in motions:
        assert poses.ndim == 2 and poses.shape[1] == 27
        assert poses.dtype == dtype and poses.device.type == device.type
        assert bool(torch.isfinite(poses).all())
        assert_in_limits(model, poses)
    assert motions[0].shape == (50, 27) and motions[1].shape == (23, 27) and motions[2].shape == (40, 27)


def test_same_motion_in_float32_and_float64(model32, model64):
    for make in (wave, lambda m: random_motion(m, 30, seed=5), lambda m: static(m, "fist", 3)):
        torch.testing.assert_close(make(model32).double(), make(model64), atol=1e-6, rtol=0)


# ---------------------------------------------------------------------------------------------- wave
def test_wave_moves_one_digit_per_window(model64):
    poses = wave(model64)
    rest = model64.rest_pose()
    digit = wave_moving_digit(50)
    assert torch.equal(digit, torch.arange(5).repeat_interleave(10))
    torch.testing.assert_close(poses[:, :6], torch.zeros(50, 6, dtype=torch.float64))
    for t in range(50):
        d = DIGITS[digit[t]]
        for other in DIGITS:
            if other != d:
                assert torch.equal(poses[t, DIGIT_JOINTS[other]], rest[DIGIT_JOINTS[other]])
        assert bool((poses[t, FLEXION_JOINTS[d]] > rest[FLEXION_JOINTS[d]]).all())
        assert torch.equal(poses[t, ABDUCTION_JOINTS[d]], rest[ABDUCTION_JOINTS[d]])
    # a raised cosine per window: symmetric, up then down, close to the full bend in the middle
    for i, d in enumerate(DIGITS):
        q = poses[10 * i : 10 * (i + 1), FLEXION_JOINTS[d]]
        torch.testing.assert_close(q, q.flip(0))
        assert bool((q[1:5] > q[:4]).all())
        assert bool((q[4] > 0.95 * q.max(0).values).all())


def test_wave_bend_fractions(model64):
    peak = wave(model64, amplitude=0.8).max(0).values
    up = model64.upper
    for f in DIGITS[1:]:
        mcp, pip, dip = FLEXION_JOINTS[f]
        torch.testing.assert_close(peak[mcp] / up[mcp], peak[pip] / up[pip])  # both 0.8 of the limit
        assert 0.9 * 0.64 < float(peak[mcp] / up[mcp]) <= 0.64
        torch.testing.assert_close(peak[dip], 2.0 / 3.0 * peak[pip])
    assert bool((peak[FLEXION_JOINTS["thumb"]] < 0.8 * up[FLEXION_JOINTS["thumb"]]).all())


def test_wave_moving_digit_matches_poses(model64):
    for frames in (50, 53, 5, 12):
        poses = wave(model64, frames)
        dev = (poses - model64.rest_pose()).abs()
        per_digit = torch.stack([dev[:, DIGIT_JOINTS[d]].amax(-1) for d in DIGITS], -1)  # (T, 5)
        digit = wave_moving_digit(frames)
        assert digit.dtype == torch.long and digit.shape == (frames,)
        assert torch.equal(per_digit.argmax(-1), digit)
        assert int((per_digit > 0).sum(-1).max()) == 1
        counts = torch.bincount(digit, minlength=5)
        assert int(counts.sum()) == frames and int(counts.max() - counts.min()) <= 1
        assert bool((digit[1:] >= digit[:-1]).all())


def test_wave_palm_amplitude_and_errors(model64):
    palm = torch.tensor([0.1, -0.2, 0.5, 0.0, math.pi / 2, 0.0], dtype=torch.float64)
    poses = wave(model64, 20, palm=palm)
    assert torch.equal(poses[:, :6], palm.expand(20, 6))
    torch.testing.assert_close(wave(model64, palm=np.asarray(palm))[:, :6], palm.expand(50, 6))
    assert torch.equal(wave(model64, amplitude=0.0), model64.rest_pose(50))
    assert_in_limits(model64, wave(model64, amplitude=10.0))
    peak = wave(model64, amplitude=10.0).max(0).values
    flexion = [j for d in DIGITS for j in FLEXION_JOINTS[d]]
    abduction = [j for d in DIGITS for j in ABDUCTION_JOINTS[d]]
    assert bool((peak[flexion] >= 0.95 * model64.upper[flexion]).all())  # bends clamped onto the limits
    assert torch.equal(peak[abduction], torch.zeros(len(abduction), dtype=torch.float64))
    with pytest.raises(TorchhandError, match="frames"):
        wave(model64, 4)
    with pytest.raises(TorchhandError, match="frames"):
        wave_moving_digit(2.5)
    with pytest.raises(TorchhandError, match="amplitude"):
        wave(model64, amplitude=-0.1)
    with pytest.raises(ShapeError, match="palm"):
        wave(model64, palm=torch.zeros(7, dtype=torch.float64))
    with pytest.raises(DTypeError, match="palm"):
        wave(model64, palm=torch.zeros(6, dtype=torch.long))


# ---------------------------------------------------------------------------------------------- random
def test_random_motion_deterministic_per_seed(model64):
    a = random_motion(model64, 60, seed=7)
    assert torch.equal(a, random_motion(model64, 60, seed=7))
    assert torch.equal(a, random_motion(model64, 60, generator=torch.Generator().manual_seed(7)))
    assert not torch.allclose(a, random_motion(model64, 60, seed=8))
    torch.manual_seed(3)
    b = random_motion(model64, 10)
    torch.manual_seed(3)
    assert torch.equal(b, random_motion(model64, 10))
    with pytest.raises(TorchhandError, match="either"):
        random_motion(model64, 10, generator=torch.Generator(), seed=1)
    with pytest.raises(TorchhandError, match="smoothness"):
        random_motion(model64, 10, seed=0, smoothness=0.0)


def test_random_motion_smooth_and_inside_margin(model64):
    margin = 0.05
    lo, hi = model64.lower[6:], model64.upper[6:]
    for seed in range(4):
        poses = random_motion(model64, 150, seed=seed)
        step = (poses[1:] - poses[:-1]).abs()
        assert float(step[:, 6:].max()) <= 0.15
        assert bool((step[:, 6:] <= 2 * math.pi * ((hi - lo) / 2 - margin) / 50.0 + 1e-12).all())
        assert float((poses[2:] - 2 * poses[1:-1] + poses[:-2]).abs().max()) < 0.02  # smooth, not just slow
        assert bool((poses[:, 6:] >= lo + margin - 1e-12).all() and (poses[:, 6:] <= hi - margin + 1e-12).all())
        assert float(poses[:, :3].abs().max()) <= 0.02 + 1e-12
        assert float(poses[:, 3:6].abs().max()) <= 0.3 + 1e-9
        assert float(step[:, :3].max()) < 0.01
        assert float(poses[:, 6:].std(0).min()) > 0.005  # every joint moves


def test_random_motion_around_a_palm(model64):
    palm = torch.tensor([0.0, 0.1, 0.4, math.pi, 0.0, 0.0], dtype=torch.float64)
    poses = random_motion(model64, 30, seed=1, palm=palm, palm_rotation=0.0, palm_translation=0.0)
    torch.testing.assert_close(poses[:, :3], palm[:3].expand(30, 3))
    R = torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=torch.float64))  # half a turn about x
    torch.testing.assert_close(so3.exp(poses[:, 3:6]), R.expand(30, 3, 3), atol=1e-9, rtol=0)


# ---------------------------------------------------------------------------------------------- named poses
@pytest.mark.parametrize("side", ["right", "left"])
def test_named_poses_plausible(model64, left64, side):
    model = model64 if side == "right" else left64
    kp = {n: model.keypoints(named_pose(model, n)) for n in NAMED_POSES}
    centre = torch.zeros(3, dtype=torch.float64)  # the palm centre of the default palm placement
    tip_dist = {n: (k[list(TIPS)] - centre).norm(dim=-1) for n, k in kp.items()}
    assert bool((tip_dist["fist"] < tip_dist["open"]).all())
    assert bool((tip_dist["fist"][1:] < 0.5 * tip_dist["open"][1:]).all())
    assert float((kp["pinch"][4] - kp["pinch"][8]).norm()) < 0.02
    assert float((kp["open"][4] - kp["open"][8]).norm()) > 0.05
    # point: the index as long as in the open hand, the others curled
    straight = model.keypoints(model.rest_pose())[8].norm()
    torch.testing.assert_close(tip_dist["point"][1], straight)
    assert bool((tip_dist["point"][2:] < 0.5 * tip_dist["open"][2:]).all())
    # open: straight fingers, spread apart (fingertips further apart than the knuckles)
    spread = (kp["open"][8] - kp["open"][20]).norm() - (kp["open"][5] - kp["open"][17]).norm()
    assert float(spread) > 0.01
    assert torch.equal(named_pose(model, "open")[FLEXION_JOINTS["index"]], torch.zeros(3, dtype=torch.float64))


def test_named_poses_limits_static_and_errors(model64):
    for n in NAMED_POSES:
        p = named_pose(model64, n)
        assert p.shape == (27,)
        assert_in_limits(model64, p)
        s = static(model64, n, 4)
        assert s.shape == (4, 27) and torch.equal(s, p.expand(4, 27))
    palm = torch.arange(6, dtype=torch.float64) / 10
    assert torch.equal(static(model64, "fist", 2, palm=palm)[:, :6], palm.expand(2, 6))
    assert torch.equal(named_pose(model64, "fist")[6:], named_pose(model64, "fist", palm=palm)[6:])
    with pytest.raises(TorchhandError, match="fist"):
        named_pose(model64, "wave")
    with pytest.raises(TorchhandError, match="frames"):
        static(model64, "open", 0)


def test_fist_closing(model64):
    p = fist_closing(model64, frames=10, closing=6)
    assert p.shape == (10, 27)
    assert torch.allclose(p[0], named_pose(model64, "open")) and torch.allclose(p[5], named_pose(model64, "fist"))
    assert torch.equal(p[5:], p[5].expand(5, 27))  # held
    step = (p[1:6] - p[:5]).abs().amax(-1)
    assert bool((step > 0).all()) and float(step[2]) == pytest.approx(float(step.max()))  # fastest mid-way
    palm = torch.arange(6, dtype=torch.float64) / 10
    assert torch.equal(fist_closing(model64, palm=palm)[:, :6], palm.expand(12, 6))
    with pytest.raises(TorchhandError, match="closing"):
        fist_closing(model64, frames=4, closing=5)
    with pytest.raises(TorchhandError, match="frames"):
        fist_closing(model64, frames=1)


# ---------------------------------------------------------------------------------------------- from_array
def test_from_array_converts_and_clamps(model32):
    rng = np.random.default_rng(1)
    arr = rng.normal(0.0, 1.0, (6, 27))
    arr[0, 13] = 5.0
    arr[1, 13] = -5.0
    arr[2, :3] = [10.0, -10.0, 3.0]
    before = arr.copy()
    out = from_array(model32, arr)
    assert out.dtype == torch.float32 and out.shape == (6, 27)
    assert np.array_equal(arr, before)
    assert_in_limits(model32, out)
    assert float(out[0, 13]) == float(model32.upper[13]) and float(out[1, 13]) == float(model32.lower[13])
    torch.testing.assert_close(out[:, :6], torch.as_tensor(arr[:, :6], dtype=torch.float32))
    inside = model32.clamp(torch.as_tensor(arr, dtype=torch.float32))
    torch.testing.assert_close(out, inside)
    t = torch.as_tensor(arr)
    torch.testing.assert_close(from_array(model32, t), out)
    assert torch.equal(t, torch.as_tensor(before))
    torch.testing.assert_close(from_array(model32, arr.tolist()), out)
    assert torch.equal(from_array(model32, wave(model32)), wave(model32))


def test_from_array_errors(model32):
    good = np.zeros((3, 27))
    for bad in (np.zeros(27), np.zeros((3, 26)), np.zeros((2, 3, 27)), np.zeros((0, 27))):
        with pytest.raises(ShapeError, match="poses"):
            from_array(model32, bad)
    for bad in (good.astype(np.int64), good.astype(bool), good.astype(np.complex64), torch.zeros(3, 27).long()):
        with pytest.raises(DTypeError, match="poses"):
            from_array(model32, bad)
    with pytest.raises(DTypeError, match="poses"):
        from_array(model32, np.array([[object()] * 27]))
    with pytest.raises(DTypeError, match="poses"):
        from_array(model32, [["a"] * 27])
    for value in (np.nan, np.inf, 1e300):  # 1e300 is finite in float64, not in the model's float32
        bad = good.copy()
        bad[1, 4] = value
        with pytest.raises(NonFiniteError, match="poses"):
            from_array(model32, bad)
