import matplotlib
import matplotlib.image
import numpy as np
import pytest
import torch

from torchhand.errors import ShapeError
from torchhand.eval import plots as viz

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def assert_png(path, folder) -> np.ndarray:
    """A PNG, written atomically (no temporary file left), that differs from a blank figure of its size."""
    assert path.read_bytes()[:8] == PNG_SIGNATURE
    stray = [p.name for p in folder.iterdir() if p.name.startswith(".") or ".tmp" in p.name]
    assert stray == []
    img = matplotlib.image.imread(path)[..., :3]
    h, w = img.shape[:2]
    blank_path = folder.parent / f"blank_{folder.name}_{h}x{w}.png"
    viz.save_figure(viz.new_figure(w / 100, h / 100), blank_path)  # new_figure draws at 100 dpi
    blank = matplotlib.image.imread(blank_path)[..., :3]
    assert blank.shape == img.shape and np.ptp(blank) == 0, "a blank figure is one colour"
    assert (np.abs(img - blank).max(-1) > 0.1).mean() > 0.01, "at least 1% of the pixels are drawn"
    return img


def coloured(img: np.ndarray, colour, tol: float = 0.06) -> np.ndarray:
    """``(H, W)`` bool: the pixels of ``colour`` (a matplotlib colour spec), to within ``tol`` per channel."""
    rgb = np.array(matplotlib.colors.to_rgb(colour))
    return np.abs(img - rgb).max(-1) < tol


def assert_line_across(img: np.ndarray, colour, fraction: float = 0.5) -> None:
    """Pixels of ``colour`` span at least ``fraction`` of the image's width: a data line, not a legend swatch."""
    cols = np.flatnonzero(coloured(img, colour).any(0))
    assert cols.size and (cols.max() - cols.min()) > fraction * img.shape[1], f"no {colour} line across the plot"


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
    img = assert_png(out, tmp_path)
    left, right = img[:, : img.shape[1] // 2], img[:, img.shape[1] // 2 :]
    for half in (left, right):  # both frames: coloured ellipsoid wireframes (the rest is grey)
        assert (half.max(-1) - half.min(-1) > 0.15).sum() > 1000
    # the voxels are drawn: the same figure without them (mask all False) differs
    out = viz.plot_ellipsoids(pts, mask & False, means, covs, tmp_path / "bare.png", frames=[0, 2], titles=["a", "b"])
    assert (np.abs(assert_png(out, tmp_path) - img).max(-1) > 0.05).mean() > 0.01
    # and so are the ellipsoids: without them (zero covariances) nothing is coloured
    out = viz.plot_ellipsoids(pts[0], None, means[0], covs[0] * 0, tmp_path / "flat.png")
    flat = assert_png(out, tmp_path)
    assert (flat.max(-1) - flat.min(-1) > 0.15).sum() == 0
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
    assert coloured(assert_png(out, tmp_path), "C0").sum() > 200
    out = viz.plot_joint_angles(pose, {"exact": pose + 0.05, "paper": pose - 0.05}, tmp_path / "two.png", [0, 20])
    img = assert_png(out, tmp_path)
    assert_line_across(img, "C0") and assert_line_across(img, "C1")
    assert viz.MIDDLE_RING_JOINTS == tuple(range(9, 17))
    with pytest.raises(ShapeError):
        viz.plot_joint_angles(pose, pose[:2], tmp_path / "bad.png")
    with pytest.raises(ValueError):
        viz.plot_joint_angles(pose, pose, tmp_path / "bad.png", joint_indices=[21])


def test_plot_error_curve_success(tmp_path):
    out = viz.plot_error_over_time({"exact": torch.rand(8) * 5, "paper": np.arange(8.0)}, tmp_path / "err.png")
    img = assert_png(out, tmp_path)
    assert_line_across(img, "C0")
    assert_line_across(img, "C1")
    # the rising line: its pixels sit low at the left of the axes and high at the right (rows grow downwards)
    rows, cols = np.nonzero(coloured(img, "C1"))
    body = cols > cols.min() + 0.1 * img.shape[1]  # leave out the legend swatch, top left
    left, right = rows[body & (cols < np.median(cols[body]))], rows[body & (cols > np.median(cols[body]))]
    assert left.mean() > right.mean()
    th = torch.arange(51.0)
    out = viz.plot_curve({"a": (th, (th / 50).clamp(0, 1)), "b": (th.tolist(), [1.0] * 51)}, tmp_path / "curve.png")
    img = assert_png(out, tmp_path)
    assert_line_across(img, "C0")
    assert_line_across(img, "C1")
    out = viz.plot_success([0.1, 0.2, 0.4], {"exact": [1.0, 0.9, 0.3]}, tmp_path / "basin.png")
    assert_line_across(assert_png(out, tmp_path), "C0")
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
