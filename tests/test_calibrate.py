"""flows/calibrate.py: a tiny real fit (real stimuli, pybullet in Ray tasks, MLflow on SQLite), and its
errors before any work."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mlflow.tracking import MlflowClient

from conf import config_from_argv
from conf.cli import checked
from tasks import calibration
from tasks.grid import stage_dir
from tasks.stimuli import geometry_fingerprint
from tasks.tables import published_results
from tasks.tracking import tracking_uri

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "flows"))
import calibrate  # noqa: E402

TINY = ["stimuli.n_test=4", "physics.n_runs=2"]


def test_a_tiny_fit_writes_logs_and_reports_both_grids(tmp_path, ray_session, capsys):
    assert calibrate.main([f"data_root={tmp_path}", *TINY, "--lo=100", "--hi=1000", "--coarse=3", "--refine=1"]) == 0
    res = json.loads((tmp_path / "calibration" / "force_scale.json").read_text())
    ev = {e["force_scale"]: e["loss"] for e in res["evaluations"]}
    assert len(ev) == 1 + 3 + 2 and 1.0 in ev  # the literal scale, the coarse grid, one golden-section step
    assert res["loss"] == ev[res["force_scale"]] == min(ev.values())  # the best scale seen (4 scenes: ties)
    assert res["loss_literal"] == ev[1.0]

    table1 = np.array(published_results()["table1_ipe_grid"]["accuracy"], float)
    ours, literal = np.array(res["grid_calibrated"]), np.array(res["grid_literal"])
    assert np.array_equal(np.array(res["table1"]), table1)
    assert np.allclose(np.array(res["residuals"]), ours - table1)
    assert np.isclose(res["loss"], np.sum((ours - table1) ** 2))
    assert set(np.unique(np.concatenate([ours, literal]))) <= {0.0, 25.0, 50.0, 75.0, 100.0}  # 4 scenes a cell
    assert np.array_equal(ours[:, 0], literal[:, 0])  # phi = 0 applies no force: one column for every scale
    assert len(res["cells"]) == 25

    md = (tmp_path / "calibration" / "force_scale.md").read_text()
    for heading in ("Table 1 (paper, %)", "Ours, literal force (force_scale = 1), %", "Ours, calibrated",
                    "Residual, calibrated - Table 1"):
        assert heading in md
    # the value it prints is the fitted grid's own, to the last bit: grid_sweep given it reuses that grid
    token = f"physics.force_scale={res['force_scale']!r}"
    assert token in capsys.readouterr().out
    fitted = config_from_argv([f"data_root={tmp_path}", *TINY, token])
    assert fitted.physics.force_scale == res["force_scale"]
    folder = stage_dir(fitted, "ipe_perfect", fitted.physics.force_scale, geometry_fingerprint(fitted, "test"))
    assert len(list(folder.glob("cell-*.parquet"))) == 20

    cfg = config_from_argv([f"data_root={tmp_path}", *TINY])
    client = MlflowClient(tracking_uri(cfg))
    exp = client.get_experiment_by_name("calibrate")
    runs = client.search_runs([exp.experiment_id])
    parent = [r for r in runs if "mlflow.parentRunId" not in r.data.tags]
    children = [r for r in runs if "mlflow.parentRunId" in r.data.tags]
    assert len(parent) == 1 and len(children) == len(ev)
    m = parent[0].data.metrics
    assert m["force_scale"] == res["force_scale"] and m["loss"] == res["loss"]
    assert sum(k.startswith("residual_") for k in m) == 25
    assert np.isclose(m["residual_s0.1_p40"], ours[2, 2] - table1[2, 2])
    assert sorted(float(c.data.params["force_scale"]) for c in children) == sorted(ev)  # repr round-trips
    params = parent[0].data.params
    assert {k: params[f"calibrate.{k}"] for k in ("model", "lo", "hi", "coarse", "refine")} == {
        "model": "ipe_perfect", "lo": "100.0", "hi": "1000.0", "coarse": "3", "refine": "1"}
    assert not {"grid.models", "grid.forces", "physics.force_scale"} & set(params)  # keys it does not read
    assert params["physics.n_runs"] == "2" and params["grid.sigma"] == str(list(cfg.grid.sigma))
    artifacts = {a.path for a in client.list_artifacts(parent[0].info.run_id)}
    assert {"force_scale.json", "force_scale.md"} <= artifacts

    # every evaluation is stored cell by cell: the same calibration again (as after a kill) simulates
    # nothing and fits the same scale from the same grids
    cells = {p: p.stat().st_mtime_ns for p in (tmp_path / "predictions" / "grid").rglob("cell-*.parquet")}
    assert len(cells) == 5 + 20 * len(ev)  # the shared phi = 0 column, and 20 forced cells per scale
    assert calibrate.main([f"data_root={tmp_path}", *TINY, "--lo=100", "--hi=1000", "--coarse=3", "--refine=1"]) == 0
    again = json.loads((tmp_path / "calibration" / "force_scale.json").read_text())
    assert {p: p.stat().st_mtime_ns for p in cells} == cells and again == res


def test_the_full_ipe_can_be_fitted_on_its_posterior_samples(tmp_path, ray_session):
    """--model=ipe: the grids are the full IPE's (the cells Experiment 1 reads), from the stored posterior;
    the fit records the vision settings it depended on, and the report names the model."""
    from tasks.paper import calibration_text
    from tasks.vision import posterior_digest
    vision = ["vision.steps=200", "vision.burn_in=100", "vision.anneal_steps=50", "vision.thin=10"]
    args = [f"data_root={tmp_path}", *TINY, *vision]
    assert calibrate.main([*args, "--lo=100", "--hi=1000", "--coarse=3", "--refine=0", "--model=ipe"]) == 0
    res = json.loads((tmp_path / "calibration" / "force_scale.json").read_text())
    assert res["model"] == "ipe" and res["vision"]["steps"] == 200 and "full IPE" in res["note"]
    cfg = config_from_argv(args)
    folder = stage_dir(cfg, "ipe", res["force_scale"], posterior_digest(cfg, "test"))
    assert len(list(folder.glob("cell-*.parquet"))) == 20  # the fitted scale's forced cells, Experiment 1's
    fitted = config_from_argv([*args, f"physics.force_scale={res['force_scale']!r}"])
    assert "(of the full IPE (Bayesian vision); 4 scenes, 2 runs per cell)" in calibration_text(fitted)
    other = config_from_argv([*args, "vision.steps=300", f"physics.force_scale={res['force_scale']!r}"])
    assert "vision.steps 200, here 300" in calibration_text(other)
    from tasks.runtime import blas_kernels
    client = MlflowClient(tracking_uri(cfg))
    (run,) = [r for r in client.search_runs([client.get_experiment_by_name("calibrate").experiment_id])
              if "mlflow.parentRunId" not in r.data.tags]
    assert run.data.tags["vision_kernels.test"] == blas_kernels()  # the posterior it was fitted on
    assert run.data.params["calibrate.model"] == "ipe"  # told apart from a perfect-perception fit


class Loss:
    """A stand-in loss over the scale, remembering its evaluations as tasks.calibration.Objective does."""

    def __init__(self, f):
        self.f, self.seen = f, {}

    def __call__(self, scale):
        self.seen.setdefault(scale, (self.f(scale), None))
        return self.seen[scale][0]


def test_the_fit_is_a_scale_of_the_search_range_and_an_end_of_it_is_flagged(capsys):
    flat = Loss(lambda s: 7.0)  # every scale ties (a few scenes: whole percentages)
    flat(1.0)  # the literal scale, evaluated first by main
    assert calibration.fit_scale(flat, 100.0, 1000.0, 3, 1) == pytest.approx(100.0)  # not the literal 1 outside
    capsys.readouterr()
    bowl = Loss(lambda s: (np.log(s) - np.log(400.0)) ** 2)
    bowl(1.0)
    best = calibration.fit_scale(bowl, 100.0, 1000.0, 5, 8)
    assert abs(np.log(best / 400.0)) < 0.05 and "warning" not in capsys.readouterr().out
    falling = Loss(lambda s: -s)  # the loss still falls at hi: the range is too narrow
    falling(1.0)
    assert calibration.fit_scale(falling, 100.0, 1000.0, 3, 2) == pytest.approx(1000.0)
    assert "is an end of the search range [100, 1000]" in capsys.readouterr().out


def test_bad_options_and_a_grid_other_than_table_1s_stop_before_any_work(tmp_path, capsys):
    """The command line itself once (exit 2, one error line); every other case through the same
    checked(main) the command line calls, in this process: a Python start with Ray costs ~2 s a case."""
    out = subprocess.run([sys.executable, "flows/calibrate.py", f"data_root={tmp_path}", "--coarse=1"], cwd=ROOT,
                         capture_output=True, text=True)
    assert out.returncode == 2 and "error: --coarse must be >= 3" in out.stderr, out.stderr
    for args, words in ((["--lo=5", "--hi=2"], "need 0 < lo < hi"),
                        (["--step=2"], "--step: unknown option"), (["grid.sigma=[0,0.1]"], "grid.sigma / grid.phi"),
                        (["--model=lenet"], "--model: 'lenet' is not a model; choose from ipe, ipe_perfect"),
                        (["--model=ipe", "vision.max_blocks=3"], "vision.max_blocks"),
                        (["--refine=nan"], "--refine: expected a finite number"),
                        (["--hi=inf"], "--hi: expected a finite number"),
                        (["--coarse=3.9"], "--coarse: expected a whole number"),
                        # grid_sweep's keys it does not read: they were silently ignored
                        (["grid.models=[ipe]"], "grid.models: calibrate does not read it: it fits one model, "
                                                "chosen with --model=ipe_perfect"),
                        (["grid.forces=[calibrated]"], "grid.forces: calibrate does not read it"),
                        (["physics.force_scale=1"], "physics.force_scale: calibrate does not read it")):
        with pytest.raises(SystemExit) as stop:
            checked(calibrate.main, [f"data_root={tmp_path}", *args])
        err = capsys.readouterr().err
        assert stop.value.code == 2 and err.startswith("error: ") and words in err, (args, err)
    assert list(tmp_path.iterdir()) == []  # no stimuli, no MLflow store
