"""tasks/tracking.py on a real MLflow SQLite store: URIs, the UI command and a run's page in a real
`mlflow ui` under chromium, code version, a killed run."""
import os
import shlex
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from mlflow.tracking import MlflowClient

from conf import config_from_argv
from tasks import tracking
from helpers import chromium, free_port, wait_for_http
from tasks.tracking import Terminated, code_version, flow_run, run_page, tracking_uri, ui_command, ui_lines


def test_store_uris_and_the_ui_command(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for var in ("MLFLOW_TRACKING_URI", "MLFLOW_HOST", "MLFLOW_PORT"):
        monkeypatch.delenv(var, raising=False)
    cfg = config_from_argv(["tracking.uri=sqlite:///runs/mlflow.db"])
    assert tracking_uri(cfg) == f"sqlite:///{tmp_path / 'runs' / 'mlflow.db'}"  # works from any folder
    assert ui_command(cfg) == f"mlflow ui --backend-store-uri sqlite:///{tmp_path / 'runs' / 'mlflow.db'}"
    assert tracking_uri(config_from_argv([])) == f"sqlite:///{tmp_path / 'data' / 'mlflow.db'}"
    server = config_from_argv(["tracking.uri=http://mlflow:5000"])
    assert tracking_uri(server) == "http://mlflow:5000"
    assert ui_command(server) == "python -m webbrowser http://mlflow:5000"
    assert tracking_uri(config_from_argv(["tracking.uri=./mlruns"])) == str(tmp_path / "mlruns")  # a file store
    spaced = config_from_argv([f"data_root={tmp_path / 'my data'}"])  # the printed command survives the shell
    assert ui_command(spaced) == f"mlflow ui --backend-store-uri 'sqlite:///{tmp_path / 'my data' / 'mlflow.db'}'"
    assert run_page(cfg, "3", "ab12") == "http://127.0.0.1:5000/#/experiments/3/runs/ab12?workflowType=machine_learning"
    assert run_page(config_from_argv(["tracking.uri=https://mlflow.lab/"]), "3", "ab12") == \
        "https://mlflow.lab/#/experiments/3/runs/ab12?workflowType=machine_learning"
    monkeypatch.setenv("MLFLOW_PORT", "5077")  # mlflow ui serves there, so the page is there
    assert run_page(cfg, "3", "ab12").startswith("http://127.0.0.1:5077/#/experiments/3/")
    assert run_page(config_from_argv(["tracking.uri=databricks"]), "3", "ab12") is None  # no page to print


def test_the_printed_run_page_shows_the_run_in_the_ui(tmp_path, monkeypatch):
    """The printed `mlflow ui` command serves the printed page, and chromium shows the run there in the
    UI's model-training view (MLflow 3.18 shows it as a GenAI evaluation without workflowType; the test
    fails with the parameter dropped). The UI runs on a port of its own, given as MLFLOW_PORT."""
    for var in ("MLFLOW_TRACKING_URI", "MLFLOW_HOST"):
        monkeypatch.delenv(var, raising=False)
    port = free_port()
    monkeypatch.setenv("MLFLOW_PORT", str(port))
    cfg = config_from_argv([f"data_root={tmp_path}"])
    with flow_run(cfg, "ui_check") as run:
        run.set_tags({"seen_in_the_ui": "yes"})
    _, command, page_line = ui_lines(cfg, run).splitlines()
    page_url = run_page(cfg, run.experiment_id, run.run_id)
    assert page_line.endswith(page_url) and command.strip() == ui_command(cfg) and f":{port}/" in page_url
    argv = shlex.split(command) + ["--workers", "1"]
    argv[0] = str(Path(sys.executable).parent / argv[0])  # this venv's mlflow
    # without MLflow's job runner (a queue for GenAI jobs, and its worker processes): not what is checked
    env = dict(os.environ, MLFLOW_SERVER_ENABLE_JOB_EXECUTION="false")
    log = tmp_path / "mlflow_ui.log"  # why a UI that exits did so, in the failure message
    with open(log, "w") as out:
        ui = subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT, env=env, start_new_session=True)
    try:
        wait_for_http(f"http://127.0.0.1:{port}/health", ui, log, "mlflow ui")
        with chromium() as browser:
            page = browser.new_page()
            page.goto(page_url)
            page.wait_for_selector("text=seen_in_the_ui", timeout=60000)  # the run's own tag: its page
            page.wait_for_selector("text=Model registry", timeout=60000)  # the model-training sidebar
            assert "Evaluation runs" not in page.inner_text("body")  # the GenAI sidebar's
    finally:
        try:
            os.killpg(ui.pid, signal.SIGKILL)
        except ProcessLookupError:  # it had exited already (the assertion above says why)
            pass
        ui.wait()


def test_the_code_version_comes_from_git_or_from_the_job_env(monkeypatch, tmp_path):
    monkeypatch.delenv("PHYSCENE_GIT_COMMIT", raising=False)
    v = code_version()
    assert len(v["git_commit"]) == 40 and v["git_dirty"] in ("true", "false")  # the tests run in a checkout
    monkeypatch.setenv("PHYSCENE_GIT_COMMIT", "abc123")
    monkeypatch.setenv("PHYSCENE_GIT_DIRTY", "true")
    assert code_version() == {"git_commit": "abc123", "git_dirty": "true"}
    monkeypatch.delenv("PHYSCENE_GIT_COMMIT")
    # a `git status` that fails (a timeout, a broken index) says nothing about the tree: not "clean"
    real_git, fake = shutil.which("git"), tmp_path / "bin"
    fake.mkdir()
    (fake / "git").write_text(f'#!/bin/sh\n[ "$1" = status ] && exit 128\nexec {real_git} "$@"\n')
    (fake / "git").chmod(0o755)
    monkeypatch.setenv("PATH", f"{fake}{os.pathsep}{os.environ['PATH']}")
    assert code_version() == {"git_commit": v["git_commit"], "git_dirty": "unknown"}
    monkeypatch.setattr(tracking, "ROOT", tracking.ROOT.anchor)  # no repository there: nothing claimed clean
    assert code_version() == {"git_commit": "unknown", "git_dirty": "unknown"}


def test_sigterm_ends_the_run_killed(tmp_path):
    cfg = config_from_argv([f"data_root={tmp_path}"])
    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(Terminated) as stop:
        with flow_run(cfg, "sigterm") as run:
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5)  # interrupted at once
    assert stop.value.code == 128 + signal.SIGTERM
    assert MlflowClient(tracking_uri(cfg)).get_run(run.run_id).info.status == "KILLED"
    assert signal.getsignal(signal.SIGTERM) is before  # the handler is the flow run's only
    with pytest.raises(RuntimeError):
        with flow_run(cfg, "sigterm") as run:
            raise RuntimeError("a bug")
    assert MlflowClient(tracking_uri(cfg)).get_run(run.run_id).info.status == "FAILED"
    with pytest.raises(KeyboardInterrupt):  # Ctrl-C, as Python's own SIGINT handler raises it (in the suite
        with flow_run(cfg, "sigterm") as run:  # another test's Ray Train may hold SIGINT)
            raise KeyboardInterrupt
    assert MlflowClient(tracking_uri(cfg)).get_run(run.run_id).info.status == "KILLED"


def test_the_store_and_the_rerun_comparison_follow_their_inputs(tmp_path, monkeypatch):
    """MLFLOW_TRACKING_URI chooses the store when tracking.uri is unset; a run is compared only with an
    earlier one of the same config and the same human-response file (its content, tagged)."""
    store_uri = f"sqlite:///{tmp_path / 'elsewhere.db'}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", store_uri)
    cfg = config_from_argv([f"data_root={tmp_path / 'data'}"])
    assert tracking_uri(cfg) == store_uri and tracking_uri(
        config_from_argv([f"data_root={tmp_path}", f"tracking.uri=sqlite:///{tmp_path / 'x.db'}"])) != store_uri
    with flow_run(cfg, "compare") as first:
        assert first.previous_run() is None
    assert first.tags["human_responses_digest"] == "none"
    assert MlflowClient(store_uri).get_run(first.run_id).data.tags["human_responses_digest"] == "none"
    assert not (tmp_path / "data" / "mlflow.db").exists()
    with flow_run(cfg, "compare") as second:
        assert second.previous_run().info.run_id == first.run_id
    answers = tmp_path / "data" / "human" / "human_responses.csv"
    answers.parent.mkdir(parents=True)
    answers.write_text("scene_id,n_responses,n_fall\ntest-000000,10,3\n")
    with flow_run(cfg, "compare") as with_humans:
        assert with_humans.tags["human_responses_digest"] not in ("none", "")
        assert with_humans.previous_run() is None  # other human data: not the same inputs
    # the same answers saved by a spreadsheet (byte-order mark, CRLF, rows in another order): the same input
    answers.write_text("scene_id,n_responses,n_fall\ntest-000001,4,4\ntest-000000,10,3\n")
    with flow_run(cfg, "compare") as two_rows:
        assert two_rows.previous_run() is None
    answers.write_bytes(b"\xef\xbb\xbfscene_id,n_responses,n_fall\r\ntest-000000,10,3\r\ntest-000001,4,4\r\n")
    with flow_run(cfg, "compare") as resaved:
        assert resaved.tags["human_responses_digest"] == two_rows.tags["human_responses_digest"]
        assert resaved.previous_run().info.run_id == two_rows.run_id
    answers.write_text("scene_id,n_responses,n_fall\ntest-000000,20,13\n")
    with flow_run(cfg, "compare") as other_humans:
        assert other_humans.tags["human_responses_digest"] != with_humans.tags["human_responses_digest"]
        assert other_humans.previous_run() is None


def test_sigterm_while_the_driver_waits_on_ray_ends_the_run_killed(tmp_path, ray_session):
    """A flow's driver spends its time in ray.wait, where Ray turns the handler's exception into
    SystemExit(1): the run must still end KILLED, with SIGTERM's exit status."""
    import ray

    @ray.remote
    def nap():
        time.sleep(60)

    cfg = config_from_argv([f"data_root={tmp_path}"])
    ref = nap.remote()
    timer = threading.Timer(1.0, os.kill, (os.getpid(), signal.SIGTERM))
    with pytest.raises(Terminated) as stop:
        with flow_run(cfg, "sigterm") as run:
            timer.start()
            ray.wait([ref], timeout=30)
    ray.cancel(ref, force=True)
    assert stop.value.code == 128 + signal.SIGTERM
    assert MlflowClient(tracking_uri(cfg)).get_run(run.run_id).info.status == "KILLED"
