"""Tests of torchhand.generate: deterministic shards, resume, job-array shards, torchrun, a real kill."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from torchhand.atomic import PAUSE_ENV
from torchhand.cli import main
from torchhand.data.dataset import LabelDataset, collate_padded
from torchhand.errors import TorchhandError
from torchhand.generate import GenerateConfig, config_hash, shard_plan

SMALL = ["--samples", "10", "--shard-size", "4", "--voxel-size", "0.006", "--grid-size", "32"]


def checksums(folder: Path) -> dict[str, str]:
    return {s["file"]: s["sha256"] for s in json.loads((folder / "manifest.json").read_text())["shards"]}


def run(tmp: Path, *extra: str) -> int:
    return main(["generate", *SMALL, "--out", str(tmp), *extra])


def test_shards_manifest_and_dataset(tmp_path):
    assert run(tmp_path / "a") == 0
    m = json.loads((tmp_path / "a" / "manifest.json").read_text())
    assert [s["samples"] for s in m["shards"]] == [4, 4, 2] and m["samples"] == 10
    assert [s["first_sample"] for s in m["shards"]] == [0, 4, 8]
    ds = LabelDataset(tmp_path / "a", keys=("grid", "pose", "keypoints", "points"), num_points=64)
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=10)))  # PyTorch's default collate
    assert batch["grid"].shape == (10, 32, 32, 32) and batch["points"].shape == (10, 64, 3)
    assert torch.equal(batch["index"], torch.arange(10))
    from torchhand import HandModel, HandShape

    full = LabelDataset(tmp_path / "a", keys=("shape", "side", "pose", "keypoints"))
    for i in (0, 5, 9):  # every sample's keypoints are its own hand's, at its pose
        item = full[i]
        shape = HandShape.from_vector(item["shape"])
        model = HandModel.from_shape(shape, side="left" if int(item["side"]) else "right")
        torch.testing.assert_close(item["keypoints"], model.keypoints(item["pose"]), atol=2e-6, rtol=0)
    lengths = {round(HandShape.from_vector(full[i]["shape"]).hand_length, 6) for i in (0, 4, 8)}
    assert len(lengths) == 3  # one random hand per shard
    assert json.loads((tmp_path / "a" / "manifest.json").read_text())["shards"][0]["grid_outside"] == 0
    assert not [p for p in (tmp_path / "a").iterdir() if p.name.startswith(".")]


def test_same_config_same_bytes_any_shard_alone(tmp_path):
    run(tmp_path / "a")
    run(tmp_path / "b", "--shards", "1")  # a job of a job array: one shard, no manifest yet
    assert not (tmp_path / "b" / "manifest.json").exists()
    assert sorted(p.name for p in (tmp_path / "b").iterdir()) == ["shard_00001.h5"]
    run(tmp_path / "b", "--shards", "2,0")  # the other jobs; the last one writes the manifest
    assert checksums(tmp_path / "a") == checksums(tmp_path / "b")
    run(tmp_path / "c", "--seed", "1")
    assert set(checksums(tmp_path / "c").values()).isdisjoint(checksums(tmp_path / "a").values())


def test_resume_makes_only_what_is_missing(tmp_path):
    out = tmp_path / "a"
    run(out)
    before = checksums(out)
    stamps = {p.name: p.stat().st_mtime_ns for p in out.glob("shard_*.h5")}
    (out / "shard_00001.h5").unlink()
    time.sleep(0.01)
    assert run(out) == 0
    m = json.loads((out / "manifest.json").read_text())
    assert m["made_now"] == 1 and checksums(out) == before
    assert {p.name: p.stat().st_mtime_ns for p in out.glob("shard_*.h5") if p.name != "shard_00001.h5"} == {
        k: v for k, v in stamps.items() if k != "shard_00001.h5"
    }
    (out / "shard_00002.h5").write_bytes(b"garbage")  # not a shard: made again
    run(out)
    assert checksums(out) == before


def test_config_validation_and_hash():
    base = GenerateConfig(samples=10, shard_size=4)
    assert shard_plan(base) == [(0, 0, 4), (1, 4, 4), (2, 8, 2)]
    assert config_hash(base) == config_hash(GenerateConfig(samples=10, shard_size=4, out="elsewhere", shards=[1]))
    assert config_hash(base) != config_hash(GenerateConfig(samples=10, shard_size=5))
    for bad in ({"samples": 0}, {"preset": "nope"}, {"voxel_size": 1.0}, {"shards": [3]}, {"seed": -1}):
        with pytest.raises(TorchhandError):
            GenerateConfig(**{"samples": 10, "shard_size": 4, **bad})


def test_cli_errors_are_one_line(tmp_path, capsys):
    assert run(tmp_path / "a", "--shards", "x") == 1
    assert run(tmp_path / "a", "--shards", "9") == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and "--shards" in err[0] and "shards" in err[1]


@pytest.mark.slow
def test_torchrun_gives_the_same_shards(tmp_path):
    run(tmp_path / "one")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", "-m", "torchhand",
           "generate", *SMALL, "--out", str(tmp_path / "two")]  # fmt: skip
    subprocess.run(cmd, check=True, capture_output=True, timeout=300, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert checksums(tmp_path / "two") == checksums(tmp_path / "one")
    assert json.loads((tmp_path / "two" / "manifest.json").read_text())["processes"] == 2


@pytest.mark.slow
def test_kill9_then_rerun_completes_to_the_same_checksums(tmp_path):
    run(tmp_path / "ref")
    out = tmp_path / "killed"
    env = {**os.environ, "OMP_NUM_THREADS": "1", PAUSE_ENV: "30"}
    proc = subprocess.Popen([sys.executable, "-m", "torchhand", "generate", *SMALL, "--out", str(out)], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    try:
        end = time.monotonic() + 120
        while not list(out.glob(".shard_00000.h5.tmp-*")):  # the first shard's write is held before its rename
            assert proc.poll() is None and time.monotonic() < end
            time.sleep(0.01)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert not list(out.glob("shard_*.h5")) and not (out / "manifest.json").exists()  # nothing looks complete
    assert run(out) == 0
    assert checksums(out) == checksums(tmp_path / "ref")
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # the killed write's temp is gone


def test_prior_poses_do_not_interpenetrate_and_uniform_ones_do(tmp_path):
    from torchhand import HandModel
    from torchhand.hand.prior import overlap

    run(tmp_path / "p")
    run(tmp_path / "u", "--poses", "uniform")
    model = HandModel()
    prior = LabelDataset(tmp_path / "p", keys=("pose",))
    uniform = LabelDataset(tmp_path / "u", keys=("pose",))
    p = torch.stack([prior[i]["pose"] for i in range(10)])
    u = torch.stack([uniform[i]["pose"] for i in range(10)])
    assert (overlap(model, p) <= 0.002 + 1e-6).all()
    assert not torch.equal(p, u)


def test_multiview_labels_are_consistent(tmp_path):
    from torchhand.observe.morphology import dilate

    argv = ["generate", "--preset", "multiview", "--samples", "4", "--shard-size", "4", "--cameras", "4",
            "--resolution", "96", "--voxel-size", "0.006", "--grid-size", "40", "--out", str(tmp_path)]  # fmt: skip
    assert main(argv) == 0
    m = json.loads((tmp_path / "manifest.json").read_text())
    assert m["shards"][0]["hull_outside"] == 0 and 0 <= m["shards"][0]["placement_rejection_rate"] <= 1
    ds = LabelDataset(tmp_path)
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=4, collate_fn=collate_padded)))
    assert batch["silhouettes"].shape == (4, 4, 96, 96) and batch["keypoints_2d"].shape == (4, 4, 21, 2)
    # 2D keypoints are the projections of the 3D ones with the stored cameras
    x = (batch["T_cam_world"][:, :, None, :3, :3] @ batch["keypoints"][:, None, :, :, None]).squeeze(-1)
    x = x + batch["T_cam_world"][:, :, None, :3, 3]
    uv = (batch["K"][:, :, None] @ x[..., None]).squeeze(-1)
    torch.testing.assert_close(batch["keypoints_2d"], uv[..., :2] / uv[..., 2:], atol=1e-3, rtol=1e-5)
    # every hand was placed inside every image; keypoints flagged in-image lie in the (dilated) silhouettes
    assert batch["in_image"].all()
    sd = dilate(batch["silhouettes"], 2)
    u = batch["keypoints_2d"].round().long().clamp(0, 95)
    b, c = torch.arange(4)[:, None, None], torch.arange(4)[None, :, None]
    assert sd[b, c, u[..., 1], u[..., 0]].float().mean() >= 0.98
    # the hull holds the filled voxels (>= 99% of the grid cells)
    held = (batch["grid"] & batch["hull_grid"]).flatten(1).sum(1) / batch["grid"].flatten(1).sum(1)
    assert (held >= 0.99).all(), held
    # the hull lies on the voxels' lattice: a hull cell is a hull voxel
    hull = batch["hull_points"][batch["hull_mask"]]
    assert (hull / 0.006 - torch.round(hull / 0.006)).abs().max() < 1e-3
    assert torch.equal(batch["hull_grid"].flatten(1).sum(1), batch["hull_mask"].sum(1))


def test_multiview_silhouette_noise_per_sample(tmp_path):
    from torchhand.generate import generate_shard

    base = dict(preset="multiview", samples=6, shard_size=6, cameras=4, resolution=64, voxel_size=0.008,
                grid_size=32, seed=5)  # fmt: skip
    clean, _ = generate_shard(GenerateConfig(**base), 0)
    noisy, _ = generate_shard(GenerateConfig(**base, flip=(0.001, 0.02), missing_camera=1.0, dilate=(0, 1)), 0)
    assert torch.equal(clean["pose"], noisy["pose"])  # noise is drawn after the poses and the rig
    blank = ~noisy["silhouettes"].flatten(2).any(-1)  # (S, C): one blank camera per sample
    assert (blank.sum(1) == 1).all()
    flipped = (noisy["silhouettes"] ^ clean["silhouettes"]).flatten(1).float().mean(1)
    assert len({round(float(f), 5) for f in flipped}) == 6  # each sample its own noise
    assert (noisy["hull_mask"].sum(1) > 0).all()  # carved from the cameras that are left
    for bad in (dict(erode=(2, 1)), dict(flip=(0.0, 0.9)), dict(missing_camera=1.5), dict(dilate=(0.5, 1))):
        with pytest.raises(TorchhandError):
            GenerateConfig(**base, **bad)
    with pytest.raises(TorchhandError, match="multiview"):
        GenerateConfig(flip=(0.0, 0.01))


def test_per_sample_noise_and_config_file(tmp_path, capsys):
    cfg = tmp_path / "gen.json"
    cfg.write_text(json.dumps({"samples": 6, "shard_size": 6, "voxel_size": 0.006, "grid_size": 32,
                               "jitter": [0.0, 0.002], "outliers": [0.05, 0.2], "wrist": 1.0}))  # fmt: skip
    assert main(["generate", "--config", str(cfg), "--out", str(tmp_path / "a")]) == 0
    m = json.loads((tmp_path / "a" / "manifest.json").read_text())
    assert m["config"]["jitter"] == [0.0, 0.002] and m["config"]["wrist"] == 1.0
    s = LabelDataset(tmp_path / "a", keys=("points", "labels"))
    clutter = []
    for i in range(6):
        item = s[i]
        pts, lab = item["points"][item["mask"]], item["labels"][item["mask"]]
        clutter.append(float((lab == -1).float().mean()))  # forearm and clutter voxels
        off = (pts[lab >= 0] / 0.006 - torch.round(pts[lab >= 0] / 0.006)).abs().max()
        assert off > 1e-3  # jittered off the lattice
    assert len({round(c, 4) for c in clutter}) == 6  # each sample its own outlier fraction
    # a flag on the command line overrides the file; the same file gives the same bytes
    assert main(["generate", "--config", str(cfg), "--samples", "3", "--out", str(tmp_path / "b")]) == 0
    assert json.loads((tmp_path / "b" / "manifest.json").read_text())["samples"] == 3
    assert main(["generate", "--config", str(cfg), "--out", str(tmp_path / "c")]) == 0
    assert checksums(tmp_path / "c") == checksums(tmp_path / "a")
    capsys.readouterr()
    bad = tmp_path / "bad.json"
    for text in ("{not json", json.dumps({"nope": 1}), json.dumps({"jitter": [0.002, 0.001]})):
        bad.write_text(text)
        assert main(["generate", "--config", str(bad), "--out", str(tmp_path / "d")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and "JSON" in err[0] and "nope" in err[1] and "jitter" in err[2]
    assert not (tmp_path / "d").exists() or not any((tmp_path / "d").iterdir())


def test_wrist_is_only_for_voxels():
    with pytest.raises(TorchhandError, match="wrist"):
        GenerateConfig(preset="multiview", wrist=0.5)
