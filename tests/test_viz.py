import matplotlib.image
import numpy as np
import pytest
import torch

from torchhand import viz
from torchhand.errors import ShapeError

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def assert_png(path, folder):
    assert path.read_bytes()[:8] == PNG_SIGNATURE
    img = matplotlib.image.imread(path)
    assert img.ndim == 3 and img.shape[0] > 0 and img.shape[1] > 0
    stray = [p.name for p in folder.iterdir() if p.name.startswith(".") or ".tmp" in p.name]
    assert stray == []


@pytest.fixture(scope="module")
def posed(model32):
    g = torch.Generator().manual_seed(0)
    pose = model32.rest_pose(3)
    pose[:, 6:] = model32.random_pose(3, generator=g)[:, 6:]
    means, covs = model32.gaussians(pose)
    pts = means[:, :, None] + 0.004 * torch.randn(3, 16, 20, 3, generator=g)
    return pose, means, covs, pts.reshape(3, -1, 3)


def test_plot_ellipsoids_stack_list_and_single(tmp_path, posed):
    pose, means, covs, pts = posed
    mask = torch.ones(pts.shape[:2], dtype=torch.bool)
    mask[:, -5:] = False
    out = viz.plot_ellipsoids(pts, mask, means, covs, tmp_path / "fig4.png", frames=[0, 2], titles=["a", "b"])
    assert out == tmp_path / "fig4.png"
    assert_png(out, tmp_path)
    # lists of ragged frames, numpy inputs, no mask
    lst = [pts[0, :100].numpy(), pts[1, :50].numpy()]
    out = viz.plot_ellipsoids(lst, None, [means[0], means[1]], [covs[0], covs[1]], tmp_path / "list.png")
    assert_png(out, tmp_path)
    out = viz.plot_ellipsoids(pts[0], None, means[0], covs[0], tmp_path / "one.png")
    assert_png(out, tmp_path)


def test_plot_ellipsoids_bad_input_writes_nothing(tmp_path, posed):
    pose, means, covs, pts = posed
    with pytest.raises(ShapeError):
        viz.plot_ellipsoids(pts[..., :2], None, means, covs, tmp_path / "x.png")
    with pytest.raises(ShapeError):
        viz.plot_ellipsoids(pts, None, means[:2], covs[:2], tmp_path / "x.png")
    with pytest.raises(ValueError):
        viz.plot_ellipsoids(pts, None, means, covs, tmp_path / "x.png", frames=[5])
    assert list(tmp_path.iterdir()) == []


def test_plot_joint_angles(tmp_path, posed):
    pose = posed[0].repeat(4, 1)
    out = viz.plot_joint_angles(pose, pose + 0.05, tmp_path / "fig5.png")
    assert_png(out, tmp_path)
    out = viz.plot_joint_angles(pose, {"exact": pose + 0.05, "paper": pose - 0.05}, tmp_path / "two.png", [0, 20])
    assert_png(out, tmp_path)
    assert viz.MIDDLE_RING_JOINTS == tuple(range(9, 17))
    with pytest.raises(ShapeError):
        viz.plot_joint_angles(pose, pose[:2], tmp_path / "bad.png")
    with pytest.raises(ValueError):
        viz.plot_joint_angles(pose, pose, tmp_path / "bad.png", joint_indices=[21])


def test_plot_error_curve_success(tmp_path):
    out = viz.plot_error_over_time({"exact": torch.rand(8) * 5, "paper": np.arange(8.0)}, tmp_path / "err.png")
    assert_png(out, tmp_path)
    th = torch.arange(51.0)
    out = viz.plot_curve({"a": (th, (th / 50).clamp(0, 1)), "b": (th.tolist(), [1.0] * 51)}, tmp_path / "curve.png")
    assert_png(out, tmp_path)
    out = viz.plot_success([0.1, 0.2, 0.4], {"exact": [1.0, 0.9, 0.3]}, tmp_path / "basin.png")
    assert_png(out, tmp_path)
    with pytest.raises(ShapeError):
        viz.plot_success([0.1, 0.2], {"exact": [1.0]}, tmp_path / "bad.png")
    with pytest.raises(ValueError):
        viz.plot_error_over_time({}, tmp_path / "bad.png")


def test_failed_save_leaves_no_file(tmp_path, monkeypatch):
    from matplotlib.figure import Figure

    target = tmp_path / "keep.png"
    viz.plot_error_over_time({"a": [1.0, 2.0]}, target)
    before = target.read_bytes()

    def boom(self, *a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(Figure, "savefig", boom)
    with pytest.raises(OSError):
        viz.plot_error_over_time({"a": [3.0, 1.0]}, target)
    assert target.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["keep.png"]
