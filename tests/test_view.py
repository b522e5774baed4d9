"""torchhand.view and the rerun logging of torchhand.viz: recordings are written, then read back with rerun's own
reader (``rerun.chunk.RrdReader`` and its dataframe API, ``ChunkStore.reader``) and checked against the inputs.

The tests that need rerun skip when the extra ``torchhand[view]`` is not installed; the missing-extra error, the
frame ranges and the ellipsoid axes are checked without it.
"""

import os
import subprocess
import sys
import warnings

import numpy as np
import pytest
import torch

from torchhand import HandModel
from torchhand.cli import main
from torchhand.data import read_result, read_sequence, write_result, write_sequence
from torchhand.data.pipeline import simulate_sequence
from torchhand.errors import TorchhandError, TorchhandWarning
from torchhand.estimate import ECMConfig, TrackConfig, track
from torchhand.hand import motions
from torchhand.layout import NUM_KEYPOINTS, NUM_SEGMENTS
from torchhand.observe.simulate import SimulationConfig, simulate_voxels
from torchhand.view import parse_frames
from torchhand.viz import SKELETON, ellipsoid_axes


def _reader():
    pytest.importorskip("rerun")
    pytest.importorskip("datafusion")  # rerun's dataframe API runs on DataFusion
    from rerun.chunk import RrdReader

    return RrdReader


def _table(path, contents="/**"):
    """The recording at ``path`` as a pyarrow table on the ``frame`` timeline, one row per frame."""
    store = _reader()(path).stream().collect()
    return store, store.reader(index="frame", contents=contents).sort("frame").to_arrow_table()


def _entities(store) -> set[str]:
    return {line.split()[0] for line in store.summary().splitlines()}


@pytest.fixture(scope="module")
def wave(tmp_path_factory):
    """A 6-frame wave with 3 cameras (voxels with labels, silhouettes, truth) and its exact and paper results."""
    tmp = tmp_path_factory.mktemp("view")
    model = HandModel()
    config = SimulationConfig(voxel_size=0.006, cameras=3, resolution=48)
    with warnings.catch_warnings():  # the hand leaves one of the small images: not what is tested here
        warnings.simplefilter("ignore", TorchhandWarning)
        write_sequence(tmp / "seq.h5", simulate_sequence(model, motions.wave(model, 50)[:6], config))
    seq = read_sequence(tmp / "seq.h5")
    for method in ("exact", "paper"):
        tracking = TrackConfig(ecm=ECMConfig(method=method))
        res = track(model, seq.points[None], seq.mask[None], init_pose=seq.pose[:1], config=tracking)
        write_result(tmp / f"{method}.h5", res.sequence(0), {"method": method, "hand": "default"})
    return tmp


def test_skeleton_is_the_hands_tree():
    assert len(SKELETON) == NUM_KEYPOINTS - 1
    children = sorted(b for _, b in SKELETON)
    assert children == list(range(1, NUM_KEYPOINTS))  # every keypoint but the wrist has one parent
    assert all(a < b for a, b in SKELETON)


def test_parse_frames():
    assert parse_frames(None, 4) == [0, 1, 2, 3]
    assert parse_frames("1:3", 10) == [1, 2]
    assert parse_frames(":2", 10) == [0, 1]
    assert parse_frames("-2:", 10) == [8, 9]
    assert parse_frames("0:10:4", 10) == [0, 4, 8]
    assert parse_frames("3", 10) == [3]
    for bad in ("x", "1:2:3:4", "5:5", "20:", "0:4:0", "12"):
        with pytest.raises(TorchhandError, match="--frames"):
            parse_frames(bad, 10)


def test_ellipsoid_axes_rebuild_the_covariance():
    g = torch.Generator().manual_seed(0)
    A = torch.randn(5, 3, 3, generator=g, dtype=torch.float64)
    cov = (A @ A.mT + 0.1 * torch.eye(3, dtype=torch.float64)).numpy()
    half, q = ellipsoid_axes(cov, sigma=2.0)
    x, y, z, w = np.moveaxis(q, -1, 0)
    R = np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )
    rebuilt = R @ (np.eye(3) * (half / 2.0)[..., None, :] ** 2) @ np.swapaxes(R, -1, -2)
    np.testing.assert_allclose(rebuilt, cov, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)


def test_missing_extra_is_one_line(wave, tmp_path):
    """Without rerun (its import blocked), ``view`` and ``demo --view`` fail with one line naming the extra and
    write nothing."""
    code = "import sys; sys.modules['rerun'] = None\nfrom torchhand.cli import main\nsys.exit(main(sys.argv[1:]))\n"
    for argv in (["view", str(wave / "seq.h5"), "--save", str(tmp_path / "a.rrd")],
                 ["demo", "--view", "--out", str(tmp_path / "demo")]):  # fmt: skip
        out = subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True, timeout=120)
        assert out.returncode == 1
        lines = out.stderr.strip().splitlines()
        assert len(lines) == 1 and "torchhand[view]" in lines[0] and lines[0].startswith(f"torchhand {argv[0]}: error:")
    assert os.listdir(tmp_path) == []


def test_log_frame_and_log_result_read_back(tmp_path):
    """The API for training loops: what log_frame / log_result log is what rerun's reader returns."""
    _reader()
    import rerun as rr

    from torchhand import viz

    model = HandModel()
    truth = motions.wave(model, 50)[:4]
    points, mask, labels = simulate_voxels(model, truth, SimulationConfig(voxel_size=0.008))
    est = truth + 0.02 * torch.randn(truth.shape, generator=torch.Generator().manual_seed(1))
    means, covs = model.gaussians(est)
    result = {"pose": est, "keypoints": model.keypoints(est), "loglik": torch.arange(4.0) - 10,
              "quality": torch.tensor([0.9, 0.1, -1.0, 0.7]),
              "lost": torch.tensor([False, True, False, False])}  # fmt: skip
    rec = rr.RecordingStream("torchhand-test")
    rec.save(tmp_path / "a.rrd")
    viz.log_segment_annotations(rec)
    viz.log_frame(7, points[0], mask[0], labels=labels[0], true_keypoints=model.keypoints(truth[0]), name="input",
                  recording=rec)  # fmt: skip
    assert viz.log_result(result, model, points, mask, true_keypoints=model.keypoints(truth), name="fit",
                          truth=False, recording=rec) == 4  # fmt: skip
    rec.flush()
    rec.disconnect()

    store, table = _table(tmp_path / "a.rrd")
    expected = {"/world/input/voxels", "/world/truth/skeleton", "/world/fit/voxels", "/world/fit/gaussians",
                "/world/fit/skeleton", "/metrics/keypoint_error_mm/fit", "/metrics/loglik/fit", "/metrics/quality/fit",
                "/metrics/lost/fit"}  # fmt: skip
    assert expected <= _entities(store)
    assert table.column("frame").to_pylist() == [0, 1, 2, 3, 7]
    col = {name: table.column(name).to_pylist() for name in table.column_names if name != "log_time"}
    # frame 7: the labelled voxels, as many as the mask holds, with their segment as class id
    row = 4
    vox = np.asarray(col["/world/input/voxels:Points3D:positions"][row])
    np.testing.assert_allclose(vox, points[0][mask[0]].numpy(), atol=1e-7)
    np.testing.assert_array_equal(col["/world/input/voxels:Points3D:class_ids"][row], labels[0][mask[0]].numpy())
    # frames 0-3: the Gaussians' centres, the skeleton's bones, the keypoint error and the log-likelihood
    kp, tk = model.keypoints(est).detach(), model.keypoints(truth)
    for t in range(4):
        np.testing.assert_allclose(col["/world/fit/gaussians:Ellipsoids3D:centers"][t], means[t].detach(), atol=1e-6)
        strips = np.asarray(col["/world/fit/skeleton:LineStrips3D:strips"][t])
        np.testing.assert_allclose(strips, kp[t][torch.tensor(SKELETON)].numpy(), atol=1e-6)
        err = (kp[t] - tk[t]).norm(dim=-1).mean().item() * 1e3
        assert col["/metrics/keypoint_error_mm/fit:Scalars:scalars"][t] == [pytest.approx(err, rel=1e-6)]
        assert col["/metrics/loglik/fit:Scalars:scalars"][t] == [pytest.approx(t - 10.0)]
        assert col["/metrics/lost/fit:Scalars:scalars"][t] == [1.0 if t == 1 else 0.0]  # the lost frame marked
        # responsibility colours: one per valid voxel, and the Gaussians carry one segment id each
        assert len(col["/world/fit/voxels:Points3D:colors"][t]) == int(mask[t].sum())
        assert col["/world/fit/gaussians:Ellipsoids3D:class_ids"][t] == list(range(NUM_SEGMENTS))
    # the quality of every frame but the one not recorded (-1)
    quality = col["/metrics/quality/fit:Scalars:scalars"]
    assert quality[:4] == [[pytest.approx(0.9)], [pytest.approx(0.1)], None, [pytest.approx(0.7)]]
    half = np.asarray(col["/world/fit/gaussians:Ellipsoids3D:half_sizes"][0])
    np.testing.assert_allclose(half, ellipsoid_axes(covs[0].detach())[0], rtol=1e-5)


def test_view_command_writes_a_recording(wave, tmp_path, capsys):
    """``torchhand view SEQ RESULT RESULT --save OUT.rrd --frames 1:5``: every entity, 4 frames, the results' keypoint
    error as the result files and the sequence give it, the cameras and their silhouettes."""
    out = tmp_path / "wave.rrd"
    _reader()
    argv = ["view", str(wave / "seq.h5"), str(wave / "exact.h5"), str(wave / "paper.h5"), "--save", str(out),
            "--frames", "1:5"]  # fmt: skip
    assert main(argv) == 0
    assert "4 frames, 3 cameras, results: exact, paper" in capsys.readouterr().out
    store, table = _table(out)
    names = _entities(store)
    for name in ("exact", "paper"):
        assert {f"/world/{name}/gaussians", f"/world/{name}/skeleton", f"/metrics/keypoint_error_mm/{name}",
                f"/metrics/loglik/{name}"} <= names  # fmt: skip
    assert {"/world/input/voxels", "/world/truth/skeleton"} | {
        f"/world/cameras/cam{c}/image" for c in range(3)
    } <= names
    assert table.column("frame").to_pylist() == [1, 2, 3, 4]
    seq = read_sequence(wave / "seq.h5")
    for name in ("exact", "paper"):
        res = read_result(wave / f"{name}.h5")
        err = ((res["keypoints"] - seq.keypoints).norm(dim=-1).mean(-1) * 1e3)[1:5]
        got = [v[0] for v in table.column(f"/metrics/keypoint_error_mm/{name}:Scalars:scalars").to_pylist()]
        np.testing.assert_allclose(got, err.numpy(), rtol=1e-5)
        ll = [v[0] for v in table.column(f"/metrics/loglik/{name}:Scalars:scalars").to_pylist()]
        np.testing.assert_allclose(ll, res["loglik"][1:5].double().numpy(), rtol=1e-6)
        q = [v[0] for v in table.column(f"/metrics/quality/{name}:Scalars:scalars").to_pylist()]
        np.testing.assert_allclose(q, res["quality"][1:5].double().numpy(), rtol=1e-6)
        lost = [v[0] for v in table.column(f"/metrics/lost/{name}:Scalars:scalars").to_pylist()]
        assert lost == res["lost"][1:5].double().tolist()
    img = table.column("/world/cameras/cam1/image:Image:buffer").to_pylist()[0]
    np.testing.assert_array_equal(np.asarray(img[0], dtype=np.uint8), seq.silhouettes[1, 1].numpy().ravel() * 255)
    assert len(_reader()(out).blueprints()) == 1  # the side-by-side layout travels with the recording
    # and the viewer's own loader accepts the file
    check = subprocess.run([sys.executable, "-m", "rerun_cli", "rrd", "verify", str(out)], capture_output=True,
                           text=True, timeout=120)  # fmt: skip
    assert check.returncode == 0, check.stderr


def test_view_command_errors(wave, tmp_path, capsys):
    _reader()
    seq = str(wave / "seq.h5")
    assert main(["view", seq, "--save", str(tmp_path / "a.rrd"), "--frames", "9:"]) == 1
    assert "selects no frame" in capsys.readouterr().err
    assert main(["view", seq, "--save", seq]) == 1  # the output is an input
    assert "error" in capsys.readouterr().err
    env_display = {k: os.environ.pop(k) for k in ("DISPLAY", "WAYLAND_DISPLAY") if k in os.environ}
    try:
        if sys.platform.startswith("linux"):
            assert main(["view", seq]) == 1
            assert "--save" in capsys.readouterr().err
    finally:
        os.environ.update(env_display)
    assert not list(tmp_path.iterdir())


@pytest.mark.slow
def test_demo_view_records_every_fit(tmp_path):
    """``torchhand demo --view`` (reduced sizes): demo.rrd holds the four fits over all frames."""
    _reader()
    out = tmp_path / "demo"
    assert main(["demo", "--view", "--frames", "5", "--cameras", "3", "--voxel-size", "0.008", "--out", str(out)]) == 0
    store, table = _table(out / "demo.rrd")
    names = _entities(store)
    for fit in ("cylinders_exact", "cylinders_paper", "hull_exact", "hull_paper"):
        assert {f"/world/{fit}/gaussians", f"/metrics/keypoint_error_mm/{fit}"} <= names
    assert {"/world/hull_exact/voxels", "/world/input/voxels", "/world/cameras/cam2/image"} <= names
    assert table.column("frame").to_pylist() == [0, 1, 2, 3, 4]
