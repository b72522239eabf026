"""The cluster schedule piece for real: schedule/ray_job_submit.sh submits the grid sweep, through a Ray
head's dashboard, to that cluster; the job finishes and its MLflow run is tagged as scheduled."""
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
from pathlib import Path

import pyarrow.parquet as pq
from mlflow.tracking import MlflowClient

from helpers import TINY_GRID, free_ports, wait_for_http

ROOT = Path(__file__).resolve().parents[1]


def test_ray_job_submit_runs_the_grid_sweep_on_the_cluster(tmp_path):
    venv_bin = str(Path(sys.executable).parent)
    # Ray 2.60's heads ask for a token by default; a throwaway local head needs none
    env = dict(os.environ, RAY_AUTH_MODE="disabled", PATH=venv_bin + os.pathsep + os.environ["PATH"])
    env.pop("RAY_ADDRESS", None)
    names = ("port", "dashboard-port", "dashboard-agent-listen-port", "dashboard-agent-grpc-port",
             "metrics-export-port", "runtime-env-agent-port", "ray-client-server-port")
    ports = dict(zip(names, free_ports(len(names))))  # distinct: Ray refuses one port for two components
    dashboard = ports["dashboard-port"]
    # a head of its own (own ports and temp dir; the test session's Ray is untouched), killed with its group;
    # a short temp dir: Ray's socket paths must fit in 107 characters
    temp = tempfile.mkdtemp(prefix="rayh-", dir="/tmp")
    head_log = tmp_path / "ray_head.log"  # why a head that exits did so, in the failure message
    with open(head_log, "w") as log:
        head = subprocess.Popen([str(Path(venv_bin) / "ray"), "start", "--head", "--block", "--num-cpus=2",
                                 "--include-dashboard=true", "--dashboard-host=127.0.0.1", "--disable-usage-stats",
                                 f"--temp-dir={temp}", *[f"--{k}={v}" for k, v in ports.items()]],
                                env=env, start_new_session=True, stdout=log, stderr=subprocess.STDOUT)
    try:
        wait_for_http(f"http://127.0.0.1:{dashboard}/api/version", head, head_log, "the Ray head")
        data = tmp_path / "shared"
        job = subprocess.run(["bash", "schedule/ray_job_submit.sh", *TINY_GRID], cwd=ROOT, capture_output=True, text=True,
                             env=dict(env, RAY_DASHBOARD=f"http://127.0.0.1:{dashboard}", DATA_ROOT=str(data)),
                             timeout=600)
        assert job.returncode == 0, job.stdout[-3000:] + job.stderr[-3000:]
        assert "succeeded" in job.stdout + job.stderr
    finally:
        if head.poll() is None:
            os.killpg(head.pid, signal.SIGKILL)
        head.wait()
        shutil.rmtree(temp, ignore_errors=True)
    client = MlflowClient(f"sqlite:///{data / 'mlflow.db'}")
    runs = client.search_runs([client.get_experiment_by_name("grid_sweep").experiment_id],
                              "tags.trigger = 'scheduled'")
    parents = [r for r in runs if "mlflow.parentRunId" not in r.data.tags]
    assert len(parents) == 1 and parents[0].info.status == "FINISHED"
    assert parents[0].data.params["profile"] == "paper" and parents[0].data.params["stimuli.n_test"] == "6"
    # the job ran from an upload without .git: the script carried the checkout's commit to the run's tags
    head_commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    assert parents[0].data.tags["git_commit"] == head_commit
    assert parents[0].data.tags["git_dirty"] in ("true", "false")
    report = next((data / "reports" / "grid_sweep").iterdir())
    assert pq.read_table(report / "predictions.parquet").num_rows == 2 * 2 * 4 * 6


def test_the_submit_script_retries_only_a_head_without_its_job_agent(tmp_path):
    """A head just started can refuse a job before its agent is up (seen under load in CI): the script
    tries again. Any other failure is the job's and ends it with that status. RAY_BIN (a documented
    override) points at a stand-in that answers as `ray job submit` does, so the test needs no cluster."""
    calls = tmp_path / "calls"
    fake = tmp_path / "ray"
    args = tmp_path / "args"
    fake.write_text("#!/usr/bin/env bash\n"
                    f"echo call >> {calls}\n"
                    f"printf '%s\\n' \"$@\" > {args}\n"
                    f"n=$(wc -l < {calls})\n"
                    'if [ "$n" -le "${FAIL_AGENT:-0}" ]; then\n'
                    "  echo 'RuntimeError: Request failed with status code 500: No available agent to submit job, "
                    "please try again later..' >&2; exit 1\n"
                    "fi\n"
                    'if [ -n "${FAIL_JOB:-}" ]; then echo "Job failed" >&2; exit "$FAIL_JOB"; fi\n'
                    # as Ray's CLI: a job stopped with `ray job stop` exits 0
                    'if [ -n "${STOPPED:-}" ]; then echo "Job \'raysubmit_x\' was stopped"; exit 0; fi\n'
                    "echo \"Job 'raysubmit_x' succeeded\"\n")
    fake.chmod(0o755)
    env = dict(os.environ, RAY_BIN=str(fake), RAY_DASHBOARD="http://127.0.0.1:1", DATA_ROOT=str(tmp_path / "d"),
               SUBMIT_RETRY_WAIT_S="0")
    for var in ("MLFLOW_TRACKING_URI", "PUBLISHED_RESULTS"):  # passed on only when set (below)
        env.pop(var, None)

    def submit(**extra):
        calls.write_text("")
        out = subprocess.run(["bash", "schedule/ray_job_submit.sh"], cwd=ROOT, capture_output=True, text=True,
                             env=dict(env, **extra), timeout=60)
        return out, len(calls.read_text().splitlines())

    out, n = submit(FAIL_AGENT="2")
    assert out.returncode == 0 and n == 3 and "succeeded" in out.stdout, out.stdout + out.stderr
    assert "no job agent up yet; trying again in 0 s (1 of 6)" in out.stderr
    out, n = submit(FAIL_JOB="3")
    assert out.returncode == 3 and n == 1, out.stdout + out.stderr
    out, n = submit(FAIL_AGENT="9")
    assert out.returncode == 1 and n == 6, out.stdout + out.stderr
    out, n = submit(STOPPED="1")
    assert out.returncode == 1 and n == 1 and "the job was stopped" in out.stderr, out.stdout + out.stderr
    # the submitting machine's tracking store and published numbers go with the job, quotes and all
    out, n = submit(MLFLOW_TRACKING_URI="http://mlflow:5000", PUBLISHED_RESULTS='/shared/my "paper".json')
    assert out.returncode == 0
    argv = args.read_text().splitlines()
    env_vars = json.loads(argv[argv.index("--runtime-env-json") + 1])["env_vars"]
    assert env_vars["MLFLOW_TRACKING_URI"] == "http://mlflow:5000"
    assert env_vars["PUBLISHED_RESULTS"] == '/shared/my "paper".json' and "PHYSCENE_GIT_COMMIT" in env_vars
    out, n = submit()
    argv = args.read_text().splitlines()
    assert "MLFLOW_TRACKING_URI" not in json.loads(argv[argv.index("--runtime-env-json") + 1])["env_vars"]
