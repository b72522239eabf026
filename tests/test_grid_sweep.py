"""grid_sweep end to end: real Ray, real MLflow on a temporary SQLite store, real Parquet; reruns,
an added sigma, a killed run that resumes, and a Ray worker killed mid-task."""
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from mlflow.tracking import MlflowClient

from conf import config_from_argv
from tasks.grid import cell_name, run_grid, stage_dir
from tasks.physics import GEOMETRY_COLUMNS, perfect_scenes
from tasks.runtime import blas_kernels
from tasks.stimuli import dataset_fingerprint, ensure_datasets, geometry_fingerprint, read_dataset
from tasks.store import table_digest
from tasks.store import file_digest
from tasks.tables import heatmap_figure, heatmap_png, published_path
from tasks.tracking import tracking_uri
from helpers import TINY_GRID

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "flows"))
import grid_sweep  # noqa: E402

TINY = TINY_GRID


def cells_of(root, cfg, model, scale):
    inputs = geometry_fingerprint(cfg, "test")
    if model == "ipe":
        from tasks.vision import posterior_digest
        inputs = posterior_digest(cfg, "test")
    return stage_dir(cfg, model, scale, inputs)


@pytest.fixture(scope="module")
def first_run(tmp_path_factory, ray_session):
    root = tmp_path_factory.mktemp("grid")
    out = grid_sweep.main([f"data_root={root}", *TINY])
    return root, out


def test_artifacts_and_child_runs(first_run):
    root, out = first_run
    cfg = config_from_argv([f"data_root={root}", *TINY])
    for name in ("table1_md", "table1_csv", "heatmap_png", "predictions"):
        assert out["files"][name].exists()
    pred = pq.read_table(out["files"]["predictions"])
    # 2 models x 2 force readings x 4 cells x 6 scenes
    assert pred.num_rows == 2 * 2 * 4 * 6
    assert set(pred.column("model").to_pylist()) == {"ipe", "ipe_perfect"}
    assert set(pred.column("force_scale").to_pylist()) == {1.0, 350.0}
    # phi = 0 is simulated once for both readings: the same numbers under either force scale
    unforced = {}
    for r in pred.to_pylist():
        if r["phi"] == 0:
            unforced.setdefault(r["force_scale"], {})[(r["model"], r["scene_id"], r["sigma"])] = \
                (r["p_fall"], r["moved_fraction"])
    assert unforced[1.0] == unforced[350.0] and len(unforced[1.0]) == 2 * 2 * 6
    assert not any((cells_of(root, cfg, "ipe_perfect", scale) / cell_name(0.0, 0.0)).exists() for scale in (1.0, 350.0))
    p = pred.column("p_fall").to_pylist()
    assert all(0 <= v <= 1 for v in p)
    md = out["files"]["table1_md"].read_text()
    assert "(94.2, " in md and "no human figures" in md  # the paper's cell beside ours; no invented humans

    client = MlflowClient(tracking_uri(cfg))
    exp = client.get_experiment_by_name("grid_sweep")
    parent = client.get_run(out_run_id(client, exp))
    assert parent.data.tags["git_commit"] and parent.data.tags["git_dirty"] in ("true", "false")
    assert parent.data.tags["input.test"] == dataset_fingerprint(cfg, "test")
    # and what the set's files hold, whatever their shards (a shard rewritten by hand changes it)
    assert parent.data.tags["input.test.content"] == table_digest(read_dataset(cfg, "test"), ["scene_id"])
    assert parent.data.tags["published_results_digest"] == file_digest(published_path())
    assert parent.data.params["physics.n_runs"] == "3"
    # the first run of its config: nothing to compare with, so neither changed nor unchanged
    assert (parent.data.tags["previous_run"], parent.data.tags["results_changed"]) == ("none", "none")
    assert parent.data.tags["vision_kernels.test"] == blas_kernels()  # the workers are on this machine
    # the stimuli it read, as MLflow's own dataset inputs
    (used,) = client.get_run(parent.info.run_id).inputs.dataset_inputs
    assert (used.dataset.name, used.dataset.digest) == ("test", dataset_fingerprint(cfg, "test"))
    assert json.loads(used.dataset.profile) == {"num_rows": 6, "n_stable": 3, "shards": 1}
    assert used.dataset.source == str((Path(cfg.data_root) / "stimuli" / "test").resolve())
    assert {t.key: t.value for t in used.tags}["physcene.folder"] == used.dataset.source
    assert "image_png" in {c["name"] for c in json.loads(used.dataset.schema)["mlflow_colspec"]}
    children = client.search_runs([exp.experiment_id], f"tags.mlflow.parentRunId = '{parent.info.run_id}'",
                                  max_results=200)
    assert len(children) == 16
    by_name = {c.info.run_name: c for c in children}
    c = by_name["ipe_perfect-calibrated-s0.1-p40"]
    assert c.data.params["sigma"] == "0.1" and c.data.params["phi"] == "40.0"
    assert c.data.params["force_scale"] == "350.0"
    rows = [r for r in out["grids"][("ipe_perfect", "calibrated")] if r["sigma"] == 0.1 and r["phi"] == 40]
    assert c.data.metrics["acc_all"] == pytest.approx(rows[0]["acc_all"])
    arts = {a.path for a in client.list_artifacts(parent.info.run_id, "report")}
    assert {"report/table1.md", "report/table1.csv", "report/table1_heatmap.png", "report/predictions.parquet"} <= arts


def out_run_id(client, exp):
    runs = client.search_runs([exp.experiment_id], "tags.flow = 'grid_sweep'", order_by=["attributes.start_time ASC"])
    return [r for r in runs if "mlflow.parentRunId" not in r.data.tags][0].info.run_id


def test_a_missing_human_file_stops_before_any_stage(tmp_path, ray_session, capsys):
    with pytest.raises(SystemExit) as stop:
        grid_sweep.main([f"data_root={tmp_path}", *TINY, f"human.responses={tmp_path}/none.csv"])
    assert stop.value.code == 2
    err = capsys.readouterr().err
    assert f"error: human.responses: {tmp_path}/none.csv does not exist" in err
    assert list(tmp_path.iterdir()) == []  # no stage, and no MLflow store either


def latest_parent(cfg):
    client = MlflowClient(tracking_uri(cfg))
    exp = client.get_experiment_by_name("grid_sweep")
    runs = client.search_runs([exp.experiment_id], "tags.flow = 'grid_sweep'", order_by=["attributes.start_time DESC"],
                              max_results=50)
    return client, [r for r in runs if "mlflow.parentRunId" not in r.data.tags][0]


def test_same_config_again_reuses_every_stage(first_run, capsys):
    root, out = first_run
    cfg = config_from_argv([f"data_root={root}", *TINY])
    files = [p for m in ("ipe", "ipe_perfect") for s in (0.0, 1.0, 350.0) for p in cells_of(root, cfg, m, s).iterdir()]
    before = {p: p.stat().st_mtime_ns for p in files}
    _, previous = latest_parent(cfg)
    # as a scheduled run with other task sizes: where and how it runs is not what it computes
    # (another vision chunking makes another vision folder, the same posterior: the physics is reused);
    # and with keys Experiment 1 does not read (the CNNs', the behavioural design's)
    again = grid_sweep.main([f"data_root={root}", *TINY, "tracking.scheduled=true", "physics.scenes_per_task=5",
                             "vision.scenes_per_task=2", "cnn.epochs=2", "human.group_size=7"])
    assert {p: p.stat().st_mtime_ns for p in files} == before  # read from disk: a simulated cell is rewritten
    assert again["results_digest"] == out["results_digest"] and again["folder"] == out["folder"]
    _, last = latest_parent(cfg)
    assert last.data.tags["trigger"] == "scheduled"
    assert last.data.tags["config_digest"] == previous.data.tags["config_digest"]
    assert last.data.tags["previous_run"] == previous.info.run_id  # compared with the run before it
    assert last.data.tags["results_changed"] == "false"
    assert "NOTE: results differ" not in capsys.readouterr().out


def test_a_rerun_whose_results_differ_is_flagged(first_run, capsys):
    """The previous run of this config is given other results (as if the code had changed them since):
    the rerun says so in a tag the UI can filter on and in a line of its summary."""
    root, out = first_run
    cfg = config_from_argv([f"data_root={root}", *TINY])
    client, previous = latest_parent(cfg)
    client.set_tag(previous.info.run_id, "results_digest", "0" * len(out["results_digest"]))
    capsys.readouterr()
    grid_sweep.main([f"data_root={root}", *TINY])
    _, last = latest_parent(cfg)
    assert last.data.tags["previous_run"] == previous.info.run_id
    assert last.data.tags["results_changed"] == "true"
    assert last.data.tags["results_digest"] == out["results_digest"]
    assert f"NOTE: results differ from the previous run of this config ({previous.info.run_id})" in \
        capsys.readouterr().out
    # a previous run whose digest covered less (before 2026-12-15: the tables only) is not compared
    client.set_tag(last.info.run_id, "results_digest_kind", "1")
    grid_sweep.main([f"data_root={root}", *TINY])
    _, newest = latest_parent(cfg)
    assert newest.data.tags["previous_run"] == last.info.run_id and newest.data.tags["results_changed"] == "unknown"
    assert "has a results digest of an older kind: not compared" in capsys.readouterr().out


def test_a_prediction_that_changes_no_accuracy_still_flags_the_rerun(first_run, capsys):
    """One scene's p_fall moves within its side of 0.5 (as a code change could move it): every table cell
    is as before, but the results are not."""
    root, out = first_run
    cfg = config_from_argv([f"data_root={root}", *TINY])
    path = cells_of(root, cfg, "ipe_perfect", 350.0) / cell_name(0.1, 40.0)
    original = path.read_bytes()
    cell = pq.read_table(path)
    p = cell.column("p_fall").to_pylist()
    p[0] = p[0] / 2 if p[0] <= 0.5 else (1 + p[0]) / 2 if p[0] < 1 else 0.75  # pred_fall as it was
    try:
        pq.write_table(cell.set_column(cell.schema.get_field_index("p_fall"), "p_fall", pa.array(p)), path)
        again = grid_sweep.main([f"data_root={root}", *TINY])
        assert again["grids"] == out["grids"]  # no accuracy moved
        _, last = latest_parent(cfg)
        assert last.data.tags["results_changed"] == "true" and again["results_digest"] != out["results_digest"]
    finally:
        path.write_bytes(original)
    # the stored results as they were, and the report files rewritten from them for the tests after this
    assert grid_sweep.main([f"data_root={root}", *TINY])["results_digest"] == out["results_digest"]


def test_an_added_sigma_computes_only_its_cells(first_run):
    root, _ = first_run
    extra = [a if not a.startswith("grid.sigma") else "grid.sigma=[0,0.05,0.1]" for a in TINY]
    cfg = config_from_argv([f"data_root={root}", *extra, "grid.models=[ipe_perfect]"])
    folder = cells_of(root, cfg, "ipe_perfect", 350.0)
    before = {p: p.stat().st_mtime_ns for p in folder.iterdir()}
    geometry = read_dataset(cfg, "test", GEOMETRY_COLUMNS)
    run_grid(cfg, perfect_scenes(geometry), model="ipe_perfect", force_scale=350.0,
             inputs_digest=geometry_fingerprint(cfg, "test"), progress=False)
    after = {p: p.stat().st_mtime_ns for p in folder.iterdir()}
    assert {p: after[p] for p in before} == before
    assert sorted(p.name for p in set(after) - set(before)) == [cell_name(0.05, 40.0)]
    # the unforced cell is shared by every force scale: it went to the force-free grid's folder
    assert (cells_of(root, cfg, "ipe_perfect", 0.0) / cell_name(0.05, 0.0)).exists()


def test_a_change_to_the_force_alone_reuses_the_unforced_cells(first_run):
    """No setting of the force can change a phi = 0 run, so the force-free grid is not simulated again."""
    root, _ = first_run
    base = config_from_argv([f"data_root={root}", *TINY])
    for change in ("physics.force_hz=25", "physics.force_duration=0.5", "physics.force_per_block=false"):
        cfg = config_from_argv([f"data_root={root}", *TINY, change])
        assert cells_of(root, cfg, "ipe_perfect", 0.0) == cells_of(root, base, "ipe_perfect", 0.0), change
        assert cells_of(root, cfg, "ipe_perfect", 350.0) != cells_of(root, base, "ipe_perfect", 350.0), change
    # a run shorter than the default force period: its force-free folder is named all the same (named with
    # the force's defaults as a PhysicsParams, it stopped the flow: force_duration 1 > duration 0.5)
    short = [config_from_argv([f"data_root={root}", *TINY, "physics.duration=0.5", f"physics.force_duration={d}"])
             for d in (0.5, 0.25)]
    assert stage_dir(short[0], "ipe_perfect", 0.0, "x") == stage_dir(short[1], "ipe_perfect", 0.0, "x")
    assert stage_dir(short[0], "ipe_perfect", 0.0, "x") != stage_dir(base, "ipe_perfect", 0.0, "x")
    # what a phi = 0 run does read still names its folder
    moved = config_from_argv([f"data_root={root}", *TINY, "physics.move_threshold=0.2"])
    assert cells_of(root, moved, "ipe_perfect", 0.0) != cells_of(root, base, "ipe_perfect", 0.0)


def test_a_killed_run_resumes_with_identical_results(first_run, tmp_path, ray_session):
    root, out = first_run
    args = [f"data_root={tmp_path}", *TINY, "grid.models=[ipe_perfect]",
            f"ray.address={ray_session.get_runtime_context().gcs_address}"]
    cfg = config_from_argv(args)
    folders = [cells_of(tmp_path, cfg, "ipe_perfect", scale) for scale in (1.0, 0.0)]  # phi > 0, phi = 0
    proc = subprocess.Popen([sys.executable, "flows/grid_sweep.py", *args], cwd=ROOT, start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 240
    while time.time() < deadline and not any(f.exists() and any(f.glob("cell-*.parquet")) for f in folders):
        assert proc.poll() is None, "the flow ended before it could be killed"
        time.sleep(0.2)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    done_before = {p: p.stat().st_mtime_ns for f in folders for p in f.glob("cell-*.parquet")}
    assert 0 < len(done_before) < 4
    resumed = grid_sweep.main(args[:-1])
    assert {p: p.stat().st_mtime_ns for p in done_before} == done_before  # finished cells reused, not redone
    ours = pq.read_table(resumed["files"]["predictions"]).to_pylist()
    theirs = [r for r in pq.read_table(out["files"]["predictions"]).to_pylist() if r["model"] == "ipe_perfect"]
    key = lambda r: (r["force_scale"], r["sigma"], r["phi"], r["scene_id"])  # noqa: E731
    assert sorted(ours, key=key) == sorted(theirs, key=key)


def test_ctrl_c_ends_the_flow_with_one_line_and_its_run_killed(tmp_path, ray_session):
    """Ctrl-C mid-run: one line, no traceback (Ray's, from inside ray.wait, was printed), exit 130, and
    the MLflow run KILLED. (That a rerun goes on from the stored cells: the test above.)"""
    args = [f"data_root={tmp_path}", *TINY, "grid.models=[ipe_perfect]",
            f"ray.address={ray_session.get_runtime_context().gcs_address}"]
    folders = [cells_of(tmp_path, config_from_argv(args), "ipe_perfect", scale) for scale in (1.0, 0.0)]
    proc = subprocess.Popen([sys.executable, "flows/grid_sweep.py", *args], cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 240
        while time.time() < deadline and not any(f.exists() and any(f.glob("cell-*.parquet")) for f in folders):
            assert proc.poll() is None, "the flow ended before it could be interrupted"
            time.sleep(0.2)
        proc.send_signal(signal.SIGINT)
        err = proc.communicate(timeout=120)[1]
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err[-2000:]
    assert "Traceback" not in err and err.rstrip().splitlines()[-1] == \
        "interrupted (Ctrl-C): what had finished is stored; the same command goes on from there", err[-2000:]
    client = MlflowClient(tracking_uri(config_from_argv(args)))
    runs = client.search_runs([client.get_experiment_by_name("grid_sweep").experiment_id])
    assert [r.info.status for r in runs if "mlflow.parentRunId" not in r.data.tags] == ["KILLED"]


def _simulate_workers(raylet: int):
    """PIDs of this cluster's workers running a simulation task (children of our raylet only: other
    Ray instances on the machine are not ours to kill)."""
    pids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                busy = (d / "cmdline").read_bytes().startswith(b"ray::simulate_chunk")
                ppid = int(next(l for l in (d / "status").read_text().splitlines() if l.startswith("PPid:")).split()[1])
            except (OSError, StopIteration, ValueError):
                continue
            if busy and ppid == raylet:
                pids.append(int(d.name))
    return pids


def _raylet_pid(ray):
    return ray.get(ray.remote(lambda: os.getppid()).remote())


def test_a_worker_killed_mid_task_is_retried_without_changing_results(first_run, tmp_path, ray_session):
    root, out = first_run
    raylet = _raylet_pid(ray_session)
    args = [f"data_root={tmp_path}", *[a for a in TINY if not a.startswith("physics.n_runs")], "physics.n_runs=6"]
    cfg = config_from_argv(args)
    ensure_datasets(cfg, ["test"], progress=False)
    scenes = perfect_scenes(read_dataset(cfg, "test", GEOMETRY_COLUMNS))
    kills = []

    def killer():
        deadline = time.time() + 60
        while time.time() < deadline and not kills:
            pids = _simulate_workers(raylet)
            if pids:
                os.kill(pids[0], signal.SIGKILL)
                kills.append(pids[0])
            time.sleep(0.01)

    t = threading.Thread(target=killer)
    t.start()
    killed = run_grid(cfg, scenes, model="ipe_perfect", force_scale=350.0, inputs_digest="kill", progress=False)
    t.join()
    assert kills, "no simulation worker was seen to kill"
    clean = run_grid(config_from_argv([f"data_root={tmp_path}/clean", *args[1:]]), scenes, model="ipe_perfect",
                     force_scale=350.0, inputs_digest="kill", progress=False)
    assert killed.to_pylist() == clean.to_pylist()


def _report_text(cfg, folder, models) -> str:
    """grid_sweep's table1.md, from write_report itself, for grids of placeholder cells of these models."""
    from tasks.experiment1 import write_report
    rows = [{"sigma": s, "phi": p, "n": 4, "acc_all": 50.0, "acc_stable": 50.0, "acc_unstable": 50.0}
            for s in cfg.grid.sigma for p in cfg.grid.phi]
    grids = {(m, label): rows for m in models for label in cfg.grid.forces}
    return write_report(cfg, folder, grids, pa.table({"scene_id": ["a"]}), None)["table1_md"].read_text()


@pytest.mark.parametrize("forces, says", [("[literal]", []), ("[literal,calibrated]", ["phi x 350 N"])])
def test_the_report_names_only_the_force_readings_it_ran(tmp_path, forces, says):
    """A literal-only run reads no physics.force_scale (its config digest leaves it out), so its report
    does not print one."""
    cfg = config_from_argv([f"data_root={tmp_path}", f"grid.forces={forces}", "physics.force_scale=350"])
    text = _report_text(cfg, tmp_path / "r", ["ipe_perfect"])
    assert "literal = phi in Newtons" in text
    assert ("physics.force_scale" in text) == bool(says)
    for words in says:
        assert words in text


@pytest.mark.parametrize("models", ["[ipe_perfect]", "[ipe,ipe_perfect]"])
def test_the_reports_force_per_block_sentence_names_only_the_models_it_ran(tmp_path, models):
    """Whose count of blocks scales the force: the full IPE's posterior samples only when it ran."""
    cfg = config_from_argv([f"data_root={tmp_path}", f"grid.models={models}", "grid.forces=[literal]"])
    text = _report_text(cfg, tmp_path / "r", cfg.grid.models)
    assert "the true tower's for the perfect IPE" in text
    assert ("posterior sample" in text) == ("ipe," in models)
    off = config_from_argv([f"data_root={tmp_path}", f"grid.models={models}", "grid.forces=[literal]",
                            "physics.force_per_block=false"])
    text = _report_text(off, tmp_path / "r2", off.grid.models)
    assert "x n/4" not in text


def test_the_heat_maps_labels_stay_clear_of_the_panel_beside_them():
    """Each panel's sigma label and ticks sit right of the panel before it (they overlapped it)."""
    import matplotlib.pyplot as plt
    rows = [{"sigma": s, "phi": p, "acc_all": 60.0 + 10 * s + p / 10} for s in (0, 0.1) for p in (0, 40)]
    grids = {"ipe (literal)": rows, "ipe (calibrated)": rows, "ipe_perfect (literal)": rows}
    fig = heatmap_figure(grids)
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    axes = [ax for ax in fig.axes if ax.get_title()]  # the panels, not the colour bar
    assert [ax.get_title() for ax in axes] == ["paper (Table 1)", *grids]
    for left, right in zip(axes, axes[1:]):
        label = right.yaxis.get_tightbbox(renderer)  # the sigma label and the tick labels
        assert label.x0 >= left.get_window_extent(renderer).x1, (left.get_title(), right.get_title())
    plt.close(fig)
    assert heatmap_png(grids)[:8] == b"\x89PNG\r\n\x1a\n"
