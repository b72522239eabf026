"""tasks/tracking.py on a real MLflow SQLite store: URIs, the UI command, code version, a killed run."""
import os
import signal
import time

import pytest
from mlflow.tracking import MlflowClient

from conf import config_from_argv
from tasks import tracking
from tasks.tracking import Terminated, code_version, flow_run, tracking_uri, ui_command


def test_store_uris_and_the_ui_command(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    cfg = config_from_argv(["tracking.uri=sqlite:///runs/mlflow.db"])
    assert tracking_uri(cfg) == f"sqlite:///{tmp_path / 'runs' / 'mlflow.db'}"  # works from any folder
    assert ui_command(cfg) == f"mlflow ui --backend-store-uri sqlite:///{tmp_path / 'runs' / 'mlflow.db'}"
    assert tracking_uri(config_from_argv([])) == f"sqlite:///{tmp_path / 'data' / 'mlflow.db'}"
    server = config_from_argv(["tracking.uri=http://mlflow:5000"])
    assert tracking_uri(server) == "http://mlflow:5000" and ui_command(server) == "python -m webbrowser http://mlflow:5000"


def test_the_code_version_comes_from_git_or_from_the_job_env(monkeypatch):
    monkeypatch.delenv("PHYSCENE_GIT_COMMIT", raising=False)
    v = code_version()
    assert len(v["git_commit"]) == 40 and v["git_dirty"] in ("true", "false")  # the tests run in a checkout
    monkeypatch.setenv("PHYSCENE_GIT_COMMIT", "abc123")
    monkeypatch.setenv("PHYSCENE_GIT_DIRTY", "true")
    assert code_version() == {"git_commit": "abc123", "git_dirty": "true"}
    monkeypatch.setattr(tracking, "ROOT", tracking.ROOT.anchor)  # no repository there: nothing claimed clean
    monkeypatch.delenv("PHYSCENE_GIT_COMMIT")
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
