"""The README is the front door: its test command is the one CI runs, and every flow it names exists."""
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def readme_commands():
    return re.findall(r"```bash\n(.*?)\n```", (ROOT / "README.md").read_text(), re.S)


def test_ci_runs_the_readme_test_command():
    test_cmd = next(c for c in readme_commands() if "pytest" in c)
    ci = (ROOT / ".ci" / "run").read_text()
    assert test_cmd.strip() in ci
    assert "apt-get install -y -qq chromium" in ci and "sudo apt-get install -y chromium" in (ROOT / "README.md").read_text()


def test_every_flow_the_readme_names_exists():
    flows = set(re.findall(r"flows/(\w+)\.py", (ROOT / "README.md").read_text()))
    assert "grid_sweep" in flows
    for name in flows:
        assert (ROOT / "flows" / f"{name}.py").exists(), name


def test_schedule_pieces_run_the_grid_sweep_tagged_as_scheduled():
    import yaml
    sched = ROOT / "schedule"
    cron = [l for l in (sched / "crontab.example").read_text().splitlines() if l and not l.startswith("#")]
    assert len(cron) == 1 and "flows/grid_sweep.py tracking.scheduled=true" in cron[0]
    assert "grid_sweep.py tracking.scheduled=true" in (sched / "physcene-grid-sweep.service").read_text()
    assert "tracking.scheduled=true" in (sched / "ray_job_submit.sh").read_text()
    job = yaml.safe_load((sched / "raycronjob.yaml").read_text())
    assert job["apiVersion"] == "ray.io/v1" and job["kind"] == "RayCronJob"
    assert len(job["spec"]["schedule"].split()) == 5 and job["spec"]["timeZone"] == "UTC"
    spec = job["spec"]["jobTemplate"]["spec"]  # KubeRay >= 1.8: the RayJob spec one level down
    assert {"entrypoint", "rayClusterSpec"} <= set(spec) and set(job["spec"]["jobTemplate"]) <= {"metadata", "spec"}
    entry = spec["entrypoint"]
    assert "flows/grid_sweep.py" in entry and "ray.address=auto" in entry and "tracking.scheduled=true" in entry
    # every key=value those entry points pass is a real config key
    from conf import config_from_argv
    keys = [a for a in entry.split() if "=" in a and not a.startswith("data_root=/shared")]
    config_from_argv(keys)


# sha256 of ../shared/reference/zhang2016_results.json, the reference file the project was given
REFERENCE_SHA256 = "7bc5e858efe2caeed44110691d9932bfc072d65f1fc326e2783b39c2fb90e176"


def test_the_published_numbers_travel_with_the_code(tmp_path, monkeypatch):
    """conf/ holds the copy every table reads (a Ray job's working directory has no ../shared): the
    reference file byte for byte (its digest pinned, for a clone without ../shared). PUBLISHED_RESULTS
    names another file, which is then what is read."""
    import hashlib
    import json
    from tasks.tables import PUBLISHED, published_results
    assert PUBLISHED.parent == ROOT / "conf"
    assert hashlib.sha256(PUBLISHED.read_bytes()).hexdigest() == REFERENCE_SHA256
    shared = ROOT.parent / "shared" / "reference" / "zhang2016_results.json"
    if shared.exists():  # the reference itself, where this clone has it beside it
        assert hashlib.sha256(shared.read_bytes()).hexdigest() == REFERENCE_SHA256
    monkeypatch.delenv("PUBLISHED_RESULTS", raising=False)
    assert published_results()["table1_ipe_grid"]["sigma"] == [0, 0.05, 0.1, 0.15, 0.2]
    other = json.loads(PUBLISHED.read_text())
    other["table1_ipe_grid"]["accuracy"][0][0] = 12.3
    (tmp_path / "other.json").write_text(json.dumps(other))
    monkeypatch.setenv("PUBLISHED_RESULTS", str(tmp_path / "other.json"))
    assert published_results() == other
