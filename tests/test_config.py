import re
import subprocess
import sys
from pathlib import Path

import pytest

from conf import ConfigError, config_from_argv, help_text, load_config

ROOT = Path(__file__).resolve().parents[1]


def test_a_key_given_twice_takes_its_last_value():
    """As the README says: a script's defaults, then the user's overrides (schedule/ray_job_submit.sh
    sets profile=paper and ray.address=auto before the user's keys); an alias is its key."""
    cfg = config_from_argv(["profile=paper", "grid.sigma=[0,0.1]", "ray_address=auto", "profile=laptop",
                            "grid.sigma=[0.2]", "ray.address=127.0.0.1:6379"])
    assert cfg.profile == "laptop" and cfg.stimuli.n_test == load_config("laptop").stimuli.n_test
    assert cfg.grid.sigma == (0.2,) and cfg.ray.address == "127.0.0.1:6379"


def test_profiles_load_into_a_frozen_typed_config():
    laptop, paper = load_config("laptop"), load_config("paper")
    assert paper.stimuli.n_train == 200_000 and paper.stimuli.n_test == 1000
    assert laptop.stimuli.n_train < paper.stimuli.n_train
    assert paper.grid.sigma == (0.0, 0.05, 0.1, 0.15, 0.2) and paper.grid.phi == (0.0, 35.0, 40.0, 45.0, 50.0)
    with pytest.raises(Exception):
        laptop.seed = 3  # frozen


def test_overrides_dotted_keys_and_lists():
    cfg = config_from_argv(["profile=paper", "data_root=/tmp/x", "stimuli.n_test=20", "grid.sigma=[0,0.1]",
                            "stimuli.datasets=[test,train]", "render.shadows=true"])
    assert cfg.profile == "paper" and cfg.data_root == "/tmp/x"
    assert cfg.stimuli.n_test == 20 and cfg.grid.sigma == (0.0, 0.1)
    assert cfg.stimuli.datasets == ("test", "train") and cfg.render.shadows is True
    # numbers in scientific notation, which YAML 1.1 alone would read as strings
    sci = config_from_argv(["cnn.lr_lenet=1e-3", "stimuli.n_train=2e5", "physics.force_scale=4.6E2"])
    assert sci.cnn.lr_lenet == 0.001 and sci.stimuli.n_train == 200_000 and sci.physics.force_scale == 460.0
    # the spellings of the project's issues: ray_address=auto, tracking_uri=
    alias = config_from_argv(["ray_address=auto", "tracking_uri=http://mlflow:5000"])
    assert alias.ray.address == "auto" and alias.tracking.uri == "http://mlflow:5000"
    assert "ray_address= is ray.address=" in help_text()


@pytest.mark.parametrize("arg, words", [
    ("stimuli.n_tset=3", ["unknown key stimuli.n_tset", "stimuli.n_test"]),
    ("nosuch=1", ["unknown key nosuch"]),
    ("stimuli.n_test=-4", ["stimuli.n_test", ">= 2"]),
    ("stimuli.n_test=ten", ["stimuli.n_test", "integer"]),
    ("stimuli.n_test=2.5", ["stimuli.n_test", "integer"]),
    ("grid.sigma=[0,-0.1]", ["grid.sigma[1]", ">= 0"]),
    ("physics.restitution=1.5", ["physics.restitution", "<= 1"]),
    ("cnn.momentum=1", ["cnn.momentum", "< 1.0", ">= 0.0"]),
    ("stimuli.datasets=[test,tset]", ["stimuli.datasets[1]", "'tset'", "boundary_vi1"]),
    ("profile=huge", ["profile", "laptop, paper"]),
    ("render.shadows=maybe", ["render.shadows", "true or false"]),
    ("stimuli.n_test=7", ["even"]),
    ("grid.forces=[newtons]", ["grid.forces[0]", "literal, calibrated"]),
    ("grid.forces=[]", ["grid.forces", "at least one"]),
    ("n_test", ["key=value"]),
    ("tracking.uri=bogus://x", ["tracking.uri", "'bogus'", "sqlite://", "http://"]),
    ("grid.sigma=[0,0.1,0.1]", ["grid.sigma", "0.1", "twice"]),
    ("cnn.networks=[lenet,lenet]", ["cnn.networks", "'lenet'", "twice"]),
    ("stimuli.datasets=[test,test]", ["stimuli.datasets", "'test'", "twice"]),
    ("vision.min_blocks=7", ["vision.min_blocks (7)", "vision.max_blocks"]),
    ("vision.burn_in=100000", ["vision.burn_in", "vision.steps"]),
    ("vision.anneal_steps=5000", ["vision.anneal_steps", "vision.burn_in"]),
    ("physics.force_duration=3", ["physics.force_duration", "physics.duration"]),
    ("world.block_size=0.5", ["world.block_size", "0.5", "choose from 1.0"]),
    ("data_root=", ["data_root: give a folder"]),  # '' would put stimuli and mlflow.db in the current folder
    ("ray_address=bogus", ["ray.address: 'bogus' is not a Ray address", "auto, HOST:PORT or ray://HOST:PORT"]),
    ("ray.address=localhost:abc", ["ray.address: 'localhost:abc'"]),
    ("grid=5", ["grid: is a section, not a value", "grid.KEY=VALUE"]),
    ("grid.sigma=[0,", ["grid.sigma: cannot read value ('[0,'"]),  # what YAML cannot read, but for a text key
    ("seed=[1", ["seed: cannot read value"]),
    ("grid.sigma.x=1", ["grid.sigma: is a value, not a section"]),
    ("human.port.x=1", ["human.port: is a value, not a section"]),
    ("physics.force_scale=.inf", ["physics.force_scale", "finite"]),
    ("stimuli.n_train=2.5e0", ["stimuli.n_train", "integer"]),
    # YAML 1.1's octal and base-60 numbers: 0100 was read as 64 and 20:00:00 as 72000, silently
    ("vision.steps=0100", ["vision.steps: expected an integer, got '0100'", "leading zero", "decimal"]),
    ("human.port=20:00:00", ["human.port: expected an integer, got '20:00:00'"]),
    ("seed=010", ["seed: expected an integer, got '010'"]),
    ("grid.sigma=[0,1:00]", ["grid.sigma[1]: expected a number, got '1:00'"]),
    # a mistyped size is refused at once: planning the shards of 1e12 scenes took minutes and gigabytes
    ("stimuli.n_train=1e12", ["stimuli.n_train: must be ", "<= 10000000, got"]),
    ("stimuli.n_test=2000000", ["stimuli.n_test: must be ", "<= 1000000, got"]),
    # a range reads the same whichever end is crossed
    ("human.port=0", ["human.port: must be >= 1 and <= 65535, got 0"]),
    ("human.port=99999", ["human.port: must be >= 1 and <= 65535, got 99999"]),
    # a quoted true is text; flags are not keys
    ("physics.early_stop='true'", ["physics.early_stop: expected true or false, got 'true'", "without them"]),
    ("physics.early_stop=maybe", ["physics.early_stop: expected true or false, got 'maybe'"]),
    ("--help=1", ["argument '--help=1': --help takes no value"]),
    ("--seed=3", ["keys are written without dashes (seed=3)"]),
    # a training size is a whole number, refused by every flow (grid_sweep ran with it: it reads no size)
    ("cnn.sizes=[100.5]", ["cnn.sizes[0]: expected a whole number, got 100.5"]),
    # and named as given, not as the float it is held in
    ("cnn.sizes=[100,100]", ["cnn.sizes: 100 is listed twice"]),
    # close spellings, and a key given without its section
    ("grid.sigmaa=[0]", ["unknown key grid.sigmaa (did you mean grid.sigma?)"]),
    ("gird.sigma=[0]", ["unknown key gird (did you mean grid?)"]),
    ("n_runs=5", ["unknown key n_runs (did you mean physics.n_runs?)"]),
    ("scenes_per_task=5", ["(did you mean physics.scenes_per_task or vision.scenes_per_task?)"]),
])
def test_bad_values_name_the_key_and_what_is_allowed(arg, words):
    with pytest.raises(ConfigError) as e:
        config_from_argv([arg])
    for w in words:
        assert w in str(e.value)


def test_a_whole_number_key_names_its_value_as_given():
    with pytest.raises(ConfigError) as e:
        config_from_argv(["cnn.sizes=[0]"])
    assert str(e.value) == "cnn.sizes[0]: must be >= 1, got 0"  # not 0.0, the float it is held in


def test_tracking_uris_mlflow_takes_are_accepted():
    for uri in ("sqlite:////tmp/a.db", "http://mlflow:5000", "postgresql+psycopg2://u@h/db", "/tmp/mlruns"):
        assert config_from_argv([f"tracking.uri={uri}"]).tracking.uri == uri


def test_help_lists_every_key_with_default():
    text = help_text()
    for key in ("stimuli.n_train = 2000", "world.offset_sd4 = 0.29", "physics.force_scale", "vision.steps",
                "grid.sigma = [0.0, 0.05", "ray.address", "cnn.sizes = [100, 1000, 2000]"):
        assert key in text


def test_flow_cli_help_and_errors_before_any_work(tmp_path):
    py = sys.executable
    out = subprocess.run([py, "flows/make_stimuli.py", "--help"], cwd=ROOT, capture_output=True, text=True)
    assert out.returncode == 0 and "Usage:" in out.stdout and "stimuli.chunk_size" in out.stdout
    bad = subprocess.run([py, "flows/make_stimuli.py", f"data_root={tmp_path}", "stimuli.n_train=-1"],
                         cwd=ROOT, capture_output=True, text=True)
    assert bad.returncode == 2 and "stimuli.n_train" in bad.stderr
    assert not (tmp_path / "stimuli").exists()  # failed before any work


def test_the_config_digest_leaves_out_where_and_how_a_run_executes(tmp_path, monkeypatch):
    base = config_from_argv([f"data_root={tmp_path}"])
    for arg in ("data_root=/elsewhere", "ray.address=auto", "tracking.scheduled=true", "tracking.uri=http://m:5000",
                "physics.scenes_per_task=3", "stimuli.chunk_size=7", "human.port=9000", "profile=laptop"):
        assert config_from_argv([f"data_root={tmp_path}", arg]).digest() == base.digest(), arg
    for arg in ("seed=1", "physics.n_runs=3", "grid.sigma=[0,0.1]", "vision.steps=3000", "cnn.batch_size=16"):
        assert config_from_argv([f"data_root={tmp_path}", arg]).digest() != base.digest(), arg
    assert base.digest("physics") != base.digest("grid")  # named sections: just those


@pytest.mark.parametrize("profile", ["laptop", "paper"])
def test_experiment_1s_digest_leaves_out_what_it_does_not_read(profile):
    """grid_sweep's tag and report folder: the CNNs' keys, the behavioural design and the other sets' sizes
    change no Experiment 1 result, so they neither rename its reports nor end the comparison of its reruns;
    each profile's defaults keep the plain config digest (the names they had)."""
    from tasks.experiment1 import config_digest

    def both(*args):
        cfg = config_from_argv(["data_root=/tmp/unused", f"profile={profile}", *args])
        return config_digest(cfg), cfg.digest()

    default, plain = both()
    assert default == plain
    for arg in ("cnn.epochs=3", "cnn.sizes=[100]", "human.group_size=7", "human.datasets=[test]",
                "stimuli.n_train=123", "stimuli.n_boundary=4", "stimuli.n_transfer=6", "stimuli.datasets=[test]"):
        ours, whole = both(arg)
        assert ours == default and whole != plain, arg
    for arg in ("stimuli.n_test=10", "physics.n_runs=3", "grid.sigma=[0,0.1]", "vision.steps=4000", "seed=1",
                "world.density=800", "render.image_size=128"):
        assert both(arg)[0] != default, arg
    # the perfect-perception IPE alone reads no vision key
    perfect = both("grid.models=[ipe_perfect]")[0]
    assert both("grid.models=[ipe_perfect]", "vision.steps=4000", "vision.pixel_sd=0.1")[0] == perfect
    assert both("grid.models=[ipe_perfect]", "physics.n_runs=3")[0] != perfect
    # the literal reading alone reads no physics.force_scale
    literal = both("grid.forces=[literal]")[0]
    assert both("grid.forces=[literal]", "physics.force_scale=50")[0] == literal
    assert both("physics.force_scale=50")[0] != default


def test_a_relative_data_root_is_made_absolute_where_the_flow_starts(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert config_from_argv(["data_root=runs/a"]).data_root == str(tmp_path / "runs" / "a")
    assert config_from_argv([]).data_root == str(tmp_path / "data")


@pytest.mark.parametrize("arg, key, want", [
    ("data_root=2016_01", "data_root", "2016_01"),  # YAML 1.1 reads 2016_01 as the number 201601
    ("data_root=007", "data_root", "007"),
    ("data_root=on", "data_root", "on"),  # a boolean to YAML
    ("data_root=2026-12-15", "data_root", "2026-12-15"),  # a date to YAML
    ("human.admin_token=0x1F", "human.admin_token", "0x1F"),
    ("tracking.experiment=12:30", "tracking.experiment", "12:30"),  # sexagesimal 750 to YAML 1.1
    # what YAML cuts or reads as null or a mapping: the text as typed, quotes around it dropped
    ("data_root=run #3", "data_root", "run #3"), ("human.admin_token=#abc", "human.admin_token", "#abc"),
    ("human.admin_token=null", "human.admin_token", "null"), ("tracking.experiment=a: b", "tracking.experiment", "a: b"),
    ("tracking.experiment='my run'", "tracking.experiment", "my run"),
    ("physics.n_runs=7", "physics.n_runs", 7), ("physics.early_stop=false", "physics.early_stop", False),
    ("physics.force_scale=1e3", "physics.force_scale", 1000.0)])
def test_a_text_key_takes_the_text_as_typed(arg, key, want, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    obj = config_from_argv([arg])
    for part in key.split("."):
        obj = getattr(obj, part)
    if key == "data_root":
        want = str(tmp_path / want)
    assert obj == want and type(obj) is type(want)


def test_ray_addresses_ray_takes_are_accepted():
    for address in ("", "auto", "10.0.0.1:6379", "head-node:6379", "ray://head:10001", "[::1]:6379"):
        assert config_from_argv([f"ray.address={address}"]).ray.address == address


def test_a_profile_given_as_a_number_is_named_as_typed():
    with pytest.raises(ConfigError, match="profile: '1' is not a profile"):
        config_from_argv(["profile=1"])


@pytest.mark.parametrize("arg, words", [
    ("physics.dt=0.015", "physics.duration (2 s) must be a whole number of physics.dt"),
    ("physics.dt=0.3", "physics.duration (2 s) must be a whole number"),
    ("physics.force_hz=200", "physics.dt (0.01 s) must be <= 1 / physics.force_hz"),
    ("grid.sigma=[0.1,0.1000001]", "grid.sigma: 0.1000001 has more than 6 significant digits"),
    ("grid.phi=[0,40.0000001]", "grid.phi: 40.0000001 has more than 6 significant digits, which name its cell (40)"),
    ("grid.chosen_sigma=0.10000001", "grid.chosen_sigma: 0.10000001 has more than 6 significant digits"),
    ("grid.chosen_phi=40.0000001", "grid.chosen_phi: 40.0000001 has more than 6 significant digits"),
    ("stimuli.datasets=[]", "stimuli.datasets: give at least one value"),
    ("cnn.sizes=[]", "cnn.sizes: give at least one value"),
    ("cnn.networks=[]", "cnn.networks: give at least one value")])
def test_settings_that_would_run_wrong_are_refused(arg, words):
    with pytest.raises(ConfigError, match=re.escape(words)):
        config_from_argv([arg])


def test_help_for_a_profile_that_does_not_exist_is_an_error(capsys):
    from conf.cli import help_if_asked
    with pytest.raises(SystemExit) as stop:
        help_if_asked(["--help", "profile=bogus"], "usage")
    assert stop.value.code == 2 and "profile: 'bogus' is not a profile" in capsys.readouterr().err
