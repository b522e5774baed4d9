"""One tracking configuration (torchhand.estimate.track_config.TrackConfig): validation, the file form, the command
line's flags over a --config file, the tracker leaving the caller's configs alone, eval's resume settings."""

import copy
import dataclasses
import json
import warnings

import pytest
import torch

from torchhand.cli import build_parser, main
from torchhand.cli.common import TRACK_DEFAULTS, CliError, track_config
from torchhand.data import read_result, read_sequence, write_sequence
from torchhand.data.pipeline import TrackInput, simulate_sequence, stack_inputs
from torchhand.errors import FileFormatError, ObservationError, TorchhandError, TorchhandWarning
from torchhand.estimate import ECMConfig, HealthConfig, HullConfig, InitConfig, TrackConfig, track
from torchhand.estimate.track_config import TRACK_FORMAT, TrackConfigError
from torchhand.eval.evaluation import EvalConfig, result_settings
from torchhand.hand import motions
from torchhand.observe.simulate import SimulationConfig
from torchhand.solver import DampingPolicy

from .conftest import fill_frames

#: a small multi-start (as in test_tracker)
_TINY = dict(modes=("open", "relaxed"), spread_deg=(), uniform=4, screen_keep=12, keep=3, finalists=1)


def _unusual() -> TrackConfig:
    """A configuration with every section away from its defaults, tuples and optional entries included."""
    return TrackConfig(
        ecm=ECMConfig.low_lag(method="paper", coarse_to_fine=(1e-4, 2e-5), voxel_size=0.004,
                              damping=DampingPolicy(initial=1e-2, floor=1e-8, cap=1e7)),
        init=InitConfig(modes=("open",), spread_deg=(20.0, 40.0), uniform=0, ecm=ECMConfig(max_iters=12)),
        health=HealthConfig(window=5, max_deficit=0.5),
        hull_aware=True,
        hull=HullConfig(passes=2, solid_margin=0.002),
        velocity=False,
        recover=True,
        digit_restarts=True,
    )  # fmt: skip


# ---------------------------------------------------------------------------------------------- validation
def test_validation_errors_are_typed_and_name_the_setting(model):
    with pytest.raises(TrackConfigError, match="hull_aware: needs the outlier component"):
        TrackConfig(ecm=ECMConfig(outliers=False), hull_aware=True)
    with pytest.raises(TrackConfigError, match="velocity: expected True or False"):
        TrackConfig(velocity=1)
    with pytest.raises(TrackConfigError, match="ecm: expected ECMConfig, got dict"):
        TrackConfig(ecm={"method": "paper"})
    with pytest.raises(TrackConfigError, match="init.ecm"):
        TrackConfig(init=InitConfig(ecm="exact"))
    assert issubclass(TrackConfigError, TorchhandError)
    with pytest.raises(TrackConfigError, match="hull_aware"):  # the flags are checked together, too
        TrackConfig(hull_aware=True).with_flags(outliers=False)
    with pytest.raises(TrackConfigError, match="ECMConfig.method"):
        TrackConfig.from_flags(method="fast")
    empty = torch.zeros(1, 1, 0, 3, dtype=torch.float64), torch.zeros(1, 1, 0, dtype=torch.bool)
    with pytest.raises(TrackConfigError, match="config: expected a TrackConfig, got ECMConfig"):
        track(model, *empty, model.rest_pose(1), config=ECMConfig())  # the old API's config: a clear error


def test_from_flags_and_with_flags():
    assert TrackConfig.from_flags(low_lag=True) == TrackConfig(ecm=ECMConfig.low_lag())
    assert TrackConfig.from_flags(method="paper", outliers=False) == TrackConfig(
        ecm=ECMConfig(method="paper", outliers=False)
    )
    base = _unusual()
    before = copy.deepcopy(base)
    changed = base.with_flags(velocity=True, recover=False, digit_restarts=False, method="exact")
    assert base == before  # a new configuration; the old one is kept
    assert (changed.velocity, changed.recover, changed.digit_restarts, changed.ecm.method) == (
        True, False, False, "exact"
    )  # fmt: skip
    assert changed.ecm.coarse_to_fine == base.ecm.coarse_to_fine and changed.init == base.init
    assert base.with_flags() == base  # no flag given: nothing changes
    assert base.with_flags(low_lag=False) == base


# ---------------------------------------------------------------------------------------------- file form
def test_json_round_trip(tmp_path):
    for config in (TrackConfig(), _unusual()):
        data = config.to_dict()
        assert json.loads(json.dumps(data)) == data  # plain JSON values
        assert TrackConfig.from_dict(data) == config
        path = tmp_path / "track.json"
        config.save(path)
        assert TrackConfig.load(path) == config
        on_file = json.loads(path.read_text())
        assert on_file["format"] == TRACK_FORMAT and on_file["version"] == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["track.json"]  # atomic: no temporary file left
    loaded = TrackConfig.load(path)
    assert isinstance(loaded.ecm.coarse_to_fine, tuple) and isinstance(loaded.ecm.damping, DampingPolicy)
    assert isinstance(loaded.init.modes, tuple) and isinstance(loaded.init.ecm, ECMConfig)
    with pytest.raises(TrackConfigError, match="ecm.voxel_size"):
        TrackConfig(ecm=ECMConfig(voxel_size=torch.tensor([0.003, 0.004]))).to_dict()
    scalar = torch.tensor(0.004, dtype=torch.float64)
    assert TrackConfig(ecm=ECMConfig(voxel_size=scalar)).to_dict()["ecm"]["voxel_size"] == 0.004


def test_a_file_may_name_some_settings(tmp_path):
    path = tmp_path / "some.json"
    path.write_text(json.dumps({"ecm": {"max_iters": 50}, "recover": True, "init": {"ecm": {"tol": 1e-3}}}))
    got = TrackConfig.load(path)
    assert got == TrackConfig(ecm=ECMConfig(max_iters=50), recover=True, init=InitConfig(ecm=ECMConfig(tol=1e-3)))
    base = _unusual()
    over = TrackConfig.load(path, base=base)  # the rest from base, section by section
    assert over.ecm == dataclasses.replace(base.ecm, max_iters=50) and over.health == base.health
    assert over.init.ecm == dataclasses.replace(base.init.ecm, tol=1e-3) and over.init.modes == ("open",)


@pytest.mark.parametrize(
    "content, named",
    [
        ("{not json", "not JSON"),
        ("[1, 2]", "expected a JSON object"),
        ('{"ecm": {"max_itrs": 50}}', "ecm.max_itrs: unknown setting"),
        ('{"ecm": {"max_iters": "30"}}', 'ecm.max_iters: expected int, got "30"'),
        ('{"ecm": {"max_iters": 30.5}}', "ecm.max_iters: expected int"),
        ('{"velocity": 1}', "velocity: expected bool"),
        ('{"ecm": {"tol": true}}', "ecm.tol: expected float"),
        ('{"ecm": {"coarse_to_fine": [1e-4, "big"]}}', r"ecm.coarse_to_fine\[1\]: expected float"),
        ('{"ecm": {"method": "fast"}}', "ecm: ECMConfig.method"),
        ('{"ecm": 3}', "ecm: expected an object"),
        ('{"hull": {"passes": 0}}', "hull: HullConfig.passes"),
        ('{"ecm": {"outliers": false}, "hull_aware": true}', "hull_aware: needs the outlier component"),
        ('{"format": "torchhand.shape"}', "format: expected 'torchhand.track'"),
        ('{"format": "torchhand.track", "version": 2}', "version: expected 1"),
    ],
)
def test_a_malformed_file_names_the_file_and_the_setting(tmp_path, content, named):
    path = tmp_path / "bad.json"
    path.write_text(content)
    with pytest.raises(FileFormatError, match=named) as e:
        TrackConfig.load(path)
    assert str(path) in str(e.value)


# ---------------------------------------------------------------------------------- the command line's flags
@pytest.mark.parametrize("command", ["track", "calibrate", "eval"])
def test_flags_override_the_config_file(tmp_path, command):
    path = tmp_path / "track.json"
    TrackConfig(ecm=ECMConfig(max_iters=50, tol=5e-3), velocity=False, recover=False).save(path)

    def parsed(*flags):
        return track_config(build_parser().parse_args([command, "seq.h5", "--out", "out", *flags]))

    assert parsed() == TrackConfig(**TRACK_DEFAULTS)  # no file, no flags: the commands' defaults
    assert parsed("--config", str(path)) == TrackConfig.load(path)
    got = parsed("--config", str(path), "--method", "paper", "--low-lag", "--hull-aware")
    assert got.ecm == ECMConfig.low_lag(method="paper", tol=5e-3)  # the low-lag stop replaces the file's max_iters
    assert got.hull_aware and not got.velocity and not got.recover  # the file's, where no flag says otherwise
    got = parsed("--no-velocity", "--no-recover", "--no-outliers", "--digit-restarts")
    assert got == TrackConfig(ecm=ECMConfig(outliers=False), velocity=False, recover=False, digit_restarts=True)
    with pytest.raises(CliError, match="--hull-aware: needs the outlier component"):
        parsed("--hull-aware", "--no-outliers")
    partial = tmp_path / "partial.json"
    partial.write_text('{"ecm": {"max_iters": 7}}')
    assert parsed("--config", str(partial)) == TrackConfig(ecm=ECMConfig(max_iters=7), **TRACK_DEFAULTS)


def test_eval_tracks_with_the_commands_defaults():
    assert EvalConfig().track == TrackConfig(**TRACK_DEFAULTS)


# --------------------------------------------------------------------------------------------- the tracker
def test_the_tracker_changes_no_config_it_is_given(model):
    gt = motions.wave(model, 50)[:2]
    pts, mask, _ = fill_frames(model, gt, 0.005)
    config = TrackConfig(init=InitConfig(**_TINY), recover=True)
    before = copy.deepcopy(config)
    res = track(model, pts[None], mask[None], init="auto", config=config)
    assert config == before and config.ecm.voxel_size is None and config.init.ecm is None
    assert config.init_config().ecm is config.ecm and config.init.ecm is None
    # an init.ecm given is the initialisation's: the tracking ECM's own value gives the same tracking ...
    same = TrackConfig(init=InitConfig(**_TINY, ecm=ECMConfig()), recover=True)
    given = copy.deepcopy(same)
    again = track(model, pts[None], mask[None], init="auto", config=same)
    assert same == given and same.init_config() is same.init
    assert torch.equal(again.pose, res.pose)
    # ... and another one another start
    other = TrackConfig(init=InitConfig(**_TINY, ecm=ECMConfig(method="paper", max_iters=1)))
    assert not torch.equal(track(model, pts[None], mask[None], init="auto", config=other).pose[:, 0], res.pose[:, 0])


def test_stack_inputs_gives_the_camera_centres_when_hull_aware(tmp_path, model32):
    with warnings.catch_warnings():  # the hand leaves one of the small images: not what is tested here
        warnings.simplefilter("ignore", TorchhandWarning)
        seq = simulate_sequence(model32, motions.wave(model32, 50)[:2], SimulationConfig(cameras=3, resolution=64))
    item = TrackInput("a.h5", seq, seq.points, seq.mask, carved=False)
    _, _, start = stack_inputs([item], "pose", "cpu", torch.float64, hull_aware=True)
    assert start["camera_centers"].shape == (1, 3, 3) and start["camera_centers"].dtype == torch.float64
    torch.testing.assert_close(start["camera_centers"][0], seq.cameras.centers().double())
    assert "camera_centers" not in stack_inputs([item], "pose", "cpu", torch.float64)[2]
    blind = dataclasses.replace(seq, cameras_K=seq.cameras_K[:0], cameras_T_cam_world=seq.cameras_T_cam_world[:0],
                                silhouettes=None)  # fmt: skip
    with pytest.raises(ObservationError, match="a.h5: hull-aware tracking needs the cameras"):
        stack_inputs([TrackInput("a.h5", blind, seq.points, seq.mask, carved=False)], "pose", "cpu", torch.float32,
                     hull_aware=True)  # fmt: skip


# ------------------------------------------------------------------------------------------------ eval
def _leaves(data: dict, prefix=()):
    for key, value in data.items():
        if isinstance(value, dict):
            yield from _leaves(value, (*prefix, key))
        else:
            yield (*prefix, key), value


def _changed(value, path):
    """Another valid value of the setting at ``path`` (its current one ``value``)."""
    other = {"method": "paper", "outlier_density": "box", "stop": "step"}
    if isinstance(value, bool):
        return not value
    if isinstance(value, int):
        return value + 1
    if isinstance(value, float):
        return value * 0.5 if path[-1] in ("outlier_cap", "compact_fraction", "relaxation") else value * 2 + 1e-3
    if isinstance(value, str):
        return other[path[-1]]
    if isinstance(value, list):
        return [*value, 1e-4] if path[-1] != "modes" else value[:1]
    if value is None:
        return {"voxel_size": 0.003, "modes": ["open"], "solid_margin": 0.001, "ecm": {"max_iters": 3},
                "outlier_density": "box"}[path[-1]]  # fmt: skip
    raise AssertionError(f"no other value for {path}: {value!r}")


def test_result_settings_change_with_every_tracking_setting():
    """What --resume compares holds the whole TrackConfig: changing any one setting tracks again."""
    base = EvalConfig(inputs=["x.h5"])
    reference = result_settings(base)
    data = base.track.to_dict()  # init.ecm None (the tracking ECM) is a leaf of its own
    leaves = list(_leaves(data))
    assert len(leaves) > 50  # every section's settings are leaves
    for path, value in leaves:
        changed = copy.deepcopy(data)
        node = changed
        for key in path[:-1]:
            node = node[key]
        node[path[-1]] = _changed(value, path)
        config = TrackConfig.from_dict(changed)
        assert config != base.track, path
        assert result_settings(dataclasses.replace(base, track=config)) != reference, path
    assert result_settings(dataclasses.replace(base, track=TrackConfig(recover=True))) == reference


# ------------------------------------------------------------------------------------------ end to end
@pytest.fixture(scope="module")
def tiny_sequence(tmp_path_factory, model32):
    d = tmp_path_factory.mktemp("seq")
    sim = SimulationConfig(voxels="cylinders", cameras=2, resolution=64, voxel_size=0.006)
    with warnings.catch_warnings():  # the hand leaves one of the small images: not what is tested here
        warnings.simplefilter("ignore", TorchhandWarning)
        write_sequence(d / "wave.h5", simulate_sequence(model32, motions.wave(model32, 50)[:3], sim))
    return d / "wave.h5"


def test_cli_track_with_a_config_file_is_the_library_with_that_config(tiny_sequence, tmp_path, model32, capsys):
    torch.set_num_threads(1)
    path = tmp_path / "track.json"
    path.write_text(json.dumps({"ecm": {"method": "paper", "max_iters": 12}, "velocity": False}))
    res = tmp_path / "r.h5"
    assert main(["track", str(tiny_sequence), "--out", str(res), "--config", str(path), "--no-recover"]) == 0
    r = read_result(res)
    stored = TrackConfig.from_dict(json.loads(r["attrs"]["track"]))
    expected = TrackConfig(ecm=ECMConfig(method="paper", max_iters=12), velocity=False, recover=False)
    assert stored == expected and r["attrs"]["method"] == "paper" and r["attrs"]["recover"] == 0
    seq = read_sequence(tiny_sequence)
    direct = track(model32, seq.points[None], seq.mask[None], init_pose=seq.pose[:1], config=expected)
    assert torch.equal(r["keypoints"], direct.keypoints[0].float())
    assert torch.equal(r["iterations"], direct.iterations[0].int())
    # a malformed file: one line naming the file and the setting, nothing written
    path.write_text('{"ecm": {"max_iters": "many"}}')
    capsys.readouterr()
    assert main(["track", str(tiny_sequence), "--out", str(tmp_path / "r2.h5"), "--config", str(path)]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and str(path) in err and "ecm.max_iters" in err
    assert not (tmp_path / "r2.h5").exists()
    # --out onto the config file is refused
    expected.save(path)
    assert main(["track", str(tiny_sequence), "--out", str(path), "--config", str(path)]) == 1
    assert "is the input file" in capsys.readouterr().err


def test_cli_eval_records_the_config_files_settings(tiny_sequence, tmp_path, capsys):
    torch.set_num_threads(1)
    path = tmp_path / "track.json"
    TrackConfig(ecm=ECMConfig(max_iters=9), recover=True, velocity=False).save(path)
    out = tmp_path / "rep"
    assert main(["eval", str(tiny_sequence), "--out", str(out), "--config", str(path), "--no-plots"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert TrackConfig.from_dict(report["settings"]["track"]) == TrackConfig.load(path)
    stored = read_result(out / report["sequences"][0]["result"])
    assert json.loads(stored["attrs"]["settings"])["track"] == TrackConfig.load(path).to_dict()
    assert int(stored["iterations"].max()) <= 9
    capsys.readouterr()
