"""Interruption: signals during writes, stale temporary files, an evaluation killed and resumed.

The fast tests drive :mod:`torchhand.atomic` in this process. The slow ones start real ``torchhand`` processes and
signal them; where a write must be caught in progress, ``TORCHHAND_TEST_PAUSE_BEFORE_RENAME`` holds every write
with its temporary file complete just before the rename, and the test signals the process once that file shows.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.test_evaluate import assert_close_tree, comparable
from torchhand.atomic import (
    PAUSE_ENV,
    STALE_SECONDS,
    Interrupted,
    atomic_open,
    atomic_write_text,
    raise_interrupted,
)
from torchhand.data import hdf5
from torchhand.data.pipeline import simulate_sequence
from torchhand.data.sequence import read_sequence, write_sequence
from torchhand.estimate.track_config import TrackConfig
from torchhand.eval.evaluation import EvalConfig, evaluate
from torchhand.hand import motions
from torchhand.observe.simulate import SimulationConfig

SIM = SimulationConfig(voxels="cylinders", cameras=2, resolution=64, voxel_size=0.005)
TORCHHAND = [sys.executable, "-m", "torchhand"]


def temps(folder: Path) -> list[str]:
    """The hidden temporary files of atomic writes under ``folder``."""
    return sorted(str(p.relative_to(folder)) for p in folder.rglob(".*.tmp-*"))


def start(argv: list[str], pause: float | None = None) -> subprocess.Popen:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    env.pop(PAUSE_ENV, None)
    if pause is not None:
        env[PAUSE_ENV] = str(pause)
    return subprocess.Popen([*TORCHHAND, *argv], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def wait_for(proc: subprocess.Popen, condition, timeout: float = 120.0) -> None:
    """Poll ``condition()`` every 2 ms until it holds; fail if the process ends first."""
    end = time.monotonic() + timeout
    while not condition():
        if proc.poll() is not None:
            out, err = proc.communicate()
            pytest.fail(f"the process ended ({proc.returncode}) before the awaited moment:\n{out}\n{err[-2000:]}")
        if time.monotonic() > end:
            proc.kill()
            pytest.fail("timed out waiting")
        time.sleep(0.002)


def finish(proc: subprocess.Popen) -> tuple[int, str, str]:
    out, err = proc.communicate(timeout=120)
    return proc.returncode, out, err


@contextlib.contextmanager
def one_thread():
    """In-process tracking on one thread: this machine is shared."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(n)


@pytest.fixture
def sigterm_as_interrupt():
    previous = signal.signal(signal.SIGTERM, raise_interrupted)
    yield
    signal.signal(signal.SIGTERM, previous)


# ---------------------------------------------------------------------------------------------- in this process
def test_item8_a_signal_during_a_write_is_deferred_then_aborts_it(tmp_path, sigterm_as_interrupt):
    reached = []
    with pytest.raises(KeyboardInterrupt):
        with atomic_open(tmp_path / "a.txt") as f:
            f.write("x")
            os.kill(os.getpid(), signal.SIGINT)  # not raised inside the write: recorded
            f.write("y")
            reached.append(True)
    assert reached == [True] and os.listdir(tmp_path) == []
    with pytest.raises(Interrupted) as info:
        with atomic_open(tmp_path / "b.txt") as f:
            os.kill(os.getpid(), signal.SIGTERM)
            f.write("y")
    assert info.value.signum == signal.SIGTERM and os.listdir(tmp_path) == []
    # an HDF5 file: the signal aborts the write after the dataset in progress, before the next one
    created = []
    with pytest.raises(KeyboardInterrupt):
        with hdf5.write_file(tmp_path / "c.h5") as f:
            os.kill(os.getpid(), signal.SIGINT)
            hdf5.create_dataset(f, "a", np.zeros((4, 3)), per_frame=True)
            created.append("a")
            hdf5.create_dataset(f, "b", np.zeros((4, 3)), per_frame=True)
            created.append("b")
    assert created == [] and os.listdir(tmp_path) == []
    atomic_write_text(tmp_path / "d.txt", "after")  # handlers restored, nothing pending
    assert (tmp_path / "d.txt").read_text() == "after"
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_item8_stale_temps_of_the_same_target_are_removed_on_the_next_write(tmp_path):
    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()
    dead, alive = gone.pid, os.getpid()
    names = {
        f".out.h5.tmp-{dead}-ab12_x": False,  # its writer is gone: removed
        f".out.h5.tmp-{alive}-ab12_x": True,  # its writer runs (this process): kept
        ".out.h5.tmp-abcd1234": False,  # no pid (an older version's), untouched for long: removed
        ".out.h5.tmp-efgh5678": True,  # no pid, recent: kept
        f".other.h5.tmp-{dead}-ab12_x": True,  # another target's
        f".out.h5.tmp-2.tmp-{dead}-ab12_x": True,  # the target "out.h5.tmp-2"'s
    }
    for name in names:
        (tmp_path / name).write_text("partial")
    old = time.time() - STALE_SECONDS - 60
    os.utime(tmp_path / ".out.h5.tmp-abcd1234", (old, old))
    atomic_write_text(tmp_path / "out.h5", "new")
    kept = sorted(n for n, keep in names.items() if keep)
    assert sorted(os.listdir(tmp_path)) == sorted([*kept, "out.h5"])


# ---------------------------------------------------------------------------------------------- real processes
@pytest.mark.slow
def test_item8_ctrl_c_during_an_hdf5_write_aborts_it_with_exit_130(tmp_path):
    """Without a pause: SIGINT as soon as the temporary file shows, inside h5py's writing (which swallowed it and
    completed the file with exit 0)."""
    out = tmp_path / "s.h5"
    argv = ["simulate", "--motion", "open", "--frames", "40", "--resolution", "320", "--voxels", "none",
            "--flip", "0.3", "--out", str(out)]  # fmt: skip
    p = start(argv)
    wait_for(p, lambda: bool(temps(tmp_path)))
    p.send_signal(signal.SIGINT)
    rc, _, err = finish(p)
    assert rc == 130 and err.endswith("torchhand simulate: interrupted\n"), err[-2000:]
    assert os.listdir(tmp_path) == []


@pytest.mark.slow
@pytest.mark.parametrize(
    ("command", "sig", "code", "word"),
    [
        ("simulate", signal.SIGINT, 130, "interrupted"),
        ("simulate", signal.SIGTERM, 143, "terminated"),
        ("track", signal.SIGTERM, 143, "terminated"),
    ],
)
def test_item8_sigint_and_sigterm_remove_the_temp_and_exit_130_143(tmp_path, model32, command, sig, code, word):
    seq = tmp_path / "in" / "seq.h5"
    if command == "track":
        write_sequence(seq, simulate_sequence(model32, motions.wave(model32, 50)[:3], SIM))
        argv = ["track", str(seq), "--out", str(tmp_path / "out" / "r.h5")]
    else:
        argv = [
            "simulate",
            "--frames",
            "5",
            "--cameras",
            "2",
            "--resolution",
            "64",
            "--out",
            str(tmp_path / "out" / "s.h5"),
        ]
    (tmp_path / "out").mkdir()
    p = start(argv, pause=60)
    wait_for(p, lambda: bool(temps(tmp_path / "out")))  # the write is complete but not yet renamed
    p.send_signal(sig)
    rc, _, err = finish(p)
    assert rc == code and err.endswith(f"torchhand {command}: {word}\n"), err[-2000:]
    assert os.listdir(tmp_path / "out") == []  # no complete-looking output, no temporary file


@pytest.mark.slow
def test_item8_kill9_leaves_a_temp_that_the_next_write_removes(tmp_path):
    out = tmp_path / "s.h5"
    argv = ["simulate", "--frames", "5", "--cameras", "2", "--resolution", "64", "--out", str(out)]
    p = start(argv, pause=60)
    wait_for(p, lambda: bool(temps(tmp_path)))
    p.kill()
    assert finish(p)[0] == -signal.SIGKILL
    stale = temps(tmp_path)
    assert len(stale) == 1 and not out.exists()  # nothing can clean up after SIGKILL ...
    rc, _, err = finish(start(argv))
    assert rc == 0, err[-2000:]
    assert temps(tmp_path) == [] and read_sequence(out).num_frames == 5  # ... the next write of s.h5 does


# ---------------------------------------------------------------------------------------------- eval
@pytest.fixture(scope="module")
def eval_inputs(tmp_path_factory, model32):
    """Four short sequence files, and the uninterrupted report of the first three (one per batch)."""
    d = tmp_path_factory.mktemp("eval_in")
    files = []
    for i, name in enumerate(("a", "b", "c", "d")):
        poses = motions.random_motion(model32, 4, seed=10 + i)
        files.append(str(d / f"{name}.h5"))
        write_sequence(files[-1], simulate_sequence(model32, poses, SIM))
    ref_out = tmp_path_factory.mktemp("eval_ref")
    with one_thread():
        ref = evaluate(EvalConfig(inputs=files[:3], out=str(ref_out), batch_size=1))
    return files, ref_out, ref


def assert_same_report(out: Path, ref: dict) -> dict:
    """``out`` holds a finished report equal to ``ref`` (timings aside), every file it lists as listed, nothing
    else of a report and no temporary file."""
    got = json.loads((out / "report.json").read_text())
    assert_close_tree(comparable(ref), comparable(got), rel=1e-6)
    on_disk = {str(p.relative_to(out)) for sub in ("plots", "results") for p in (out / sub).iterdir()}
    assert on_disk | {"per_sequence.csv"} == set(got["files"])
    for path, entry in got["files"].items():
        assert (out / path).stat().st_size == entry["bytes"], path
    assert temps(out) == []
    return got


@pytest.mark.slow
def test_item7_resume_after_kill_reproduces_report(tmp_path, eval_inputs):
    files, _, ref = eval_inputs
    out = tmp_path / "rep"
    argv = ["eval", *files[:3], "--out", str(out), "--batch-size", "1"]
    p = start(argv, pause=1.0)  # each write held 1 s: kill while the second sequence's result is written
    results = out / "results"
    wait_for(p, lambda: (results / "000_a.h5").exists() and any("001_b" in t for t in temps(out)))
    p.kill()
    assert finish(p)[0] == -signal.SIGKILL
    assert sorted(os.listdir(results)) == sorted(["000_a.h5", *[Path(t).name for t in temps(out)]])
    assert not (out / "report.json").exists()
    rc, stdout, err = finish(start([*argv, "--resume"]))
    assert rc == 0, err[-2000:]
    assert "1 resumed" in stdout
    got = assert_same_report(out, ref)
    assert [s["timing"]["resumed"] for s in got["sequences"]] == [True, False, False]


@pytest.mark.slow
def test_item7_kill_while_the_report_is_written_leaves_no_mixed_report(tmp_path, eval_inputs):
    files, _, ref = eval_inputs
    out = tmp_path / "rep"
    # an earlier report in the folder: other settings, and a fourth sequence
    with one_thread():
        evaluate(EvalConfig(inputs=files, out=str(out), batch_size=1, track=TrackConfig(recover=True, velocity=False)))
    assert (out / "plots" / "curve_003_d.png").exists() and (out / "results" / "003_d.h5").exists()
    argv = ["eval", *files[:3], "--out", str(out), "--batch-size", "1"]
    p = start(argv, pause=1.0)
    wait_for(p, lambda: any(t.startswith("plots/") for t in temps(out)))  # the report's first file
    p.kill()
    assert finish(p)[0] == -signal.SIGKILL
    assert not (out / "report.json").exists()  # no report beside files of another: the old one went first
    rc, stdout, err = finish(start([*argv, "--resume"]))
    assert rc == 0, err[-2000:]
    assert "3 resumed" in stdout
    assert_same_report(out, ref)
    assert not (out / "plots" / "curve_003_d.png").exists() and not (out / "results" / "003_d.h5").exists()


@pytest.mark.slow
def test_item7_resume_under_torchrun(tmp_path, eval_inputs):
    files, ref_out, ref = eval_inputs
    out = tmp_path / "rep"
    shutil.copytree(ref_out / "results", out / "results")
    (out / "results" / "001_b.h5").unlink()  # as if killed before its result was written
    torchrun = Path(sys.executable).parent / "torchrun"
    cmd = [str(torchrun), "--standalone", "--nproc_per_node=2", "-m", "torchhand", "eval", *files[:3], "--out",
           str(out), "--batch-size", "1", "--resume"]  # fmt: skip
    p = subprocess.run(cmd, env={**os.environ, "OMP_NUM_THREADS": "1"}, capture_output=True, text=True, timeout=180)
    assert p.returncode == 0, p.stderr[-3000:]
    got = json.loads((out / "report.json").read_text())
    assert got["processes"] == 2 and got["timing"]["resumed_sequences"] == 2
    assert [(x["sequences"], x["resumed"]) for x in got["timing"]["per_process"]] == [(0, 2), (1, 0)]
    assert_same_report(out, {**ref, "processes": 2})
