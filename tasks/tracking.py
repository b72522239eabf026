"""MLflow from the driver only: one parent run per flow invocation, one child run per cell or training.

Ray tasks return data and never log (SQLite breaks under concurrent writers). The experiment and the
parent run exist before any fan-out; children point at the parent with the `mlflow.parentRunId` tag.
"""
from __future__ import annotations

import os
import shlex
import signal
import subprocess
import threading
import time
from pathlib import Path

from conf import Config
from tasks import store
from tasks.tables import published_path

ROOT = Path(__file__).resolve().parents[1]
MAX_PARAM = 6000  # MLflow's limit on a param value's length
DATABRICKS_STORES = ("databricks", "databricks-uc", "uc")  # store URIs (and schemes) that are no folder or server


def tracking_uri(cfg: Config) -> str:
    """The store: tracking.uri, else MLFLOW_TRACKING_URI, else SQLite under the data root. A relative
    SQLite path or file-store folder is made absolute, so the printed UI command works from any folder."""
    uri = cfg.tracking.uri or os.environ.get("MLFLOW_TRACKING_URI", "")
    if not uri:
        return f"sqlite:///{(Path(cfg.data_root) / 'mlflow.db').resolve()}"
    if uri.startswith("sqlite:///") and not uri.startswith("sqlite:////"):
        return f"sqlite:///{Path(uri[len('sqlite:///'):]).resolve()}"
    if ":" not in uri and uri not in DATABRICKS_STORES:  # a plain folder: MLflow's file store
        return str(Path(uri).resolve())
    return uri


def ui_command(cfg: Config) -> str:
    """The command that opens the MLflow UI on this store: a browser on a server's URL, else `mlflow ui`;
    quoted for the shell (a data root may hold spaces)."""
    uri = tracking_uri(cfg)
    if uri.startswith(("http://", "https://")):
        return f"python -m webbrowser {shlex.quote(uri)}"
    return f"mlflow ui --backend-store-uri {shlex.quote(uri)}"


def run_page(cfg: Config, experiment_id: str, run_id: str) -> str | None:
    """A run's page in the UI: on the tracking server, else where ui_command's `mlflow ui` serves it
    (127.0.0.1:5000, or MLFLOW_HOST and MLFLOW_PORT, which it reads too); None for a Databricks store.
    `workflowType=machine_learning` is the UI's "Model training" view: MLflow 3.18's UI opens an
    experiment in its GenAI view, which offers to set up tracing and lists no runs (seen in chromium)."""
    uri = tracking_uri(cfg)
    if uri.startswith(("http://", "https://")):
        base = uri.rstrip("/")
    elif uri.split(":")[0] in DATABRICKS_STORES:
        return None
    else:
        base = f"http://{os.environ.get('MLFLOW_HOST', '127.0.0.1')}:{os.environ.get('MLFLOW_PORT', '5000')}"
    return f"{base}/#/experiments/{experiment_id}/runs/{run_id}?workflowType=machine_learning"


def ui_lines(cfg: Config, run) -> str:
    """What a flow prints last about tracking: its parent run, how to open the UI, and the run's page."""
    page = run_page(cfg, run.experiment_id, run.run_id)
    return (f"MLflow run {run.run_id}; open the UI with:\n  {ui_command(cfg)}"
            + (f"\nthis run in the UI: {page}" if page else ""))


def code_version() -> dict:
    """The git commit of the code that ran, and whether the tree had uncommitted changes (a new file not
    yet added counts: it ran too). PHYSCENE_GIT_COMMIT and PHYSCENE_GIT_DIRTY, when set, win: `ray job
    submit` uploads the checkout without .git (schedule/ray_job_submit.sh sets them), as may an image."""
    if os.environ.get("PHYSCENE_GIT_COMMIT"):
        return {"git_commit": os.environ["PHYSCENE_GIT_COMMIT"],
                "git_dirty": os.environ.get("PHYSCENE_GIT_DIRTY", "unknown")}

    def git(*args):  # None when git fails: a failed `git status` must not read as a clean tree
        try:
            done = subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, timeout=10)
        except (OSError, subprocess.SubprocessError):
            return None
        return done.stdout.strip() if done.returncode == 0 else None
    commit, status = git("rev-parse", "HEAD"), git("status", "--porcelain")
    return {"git_commit": commit or "unknown",
            "git_dirty": "unknown" if not commit or status is None else str(bool(status)).lower()}


def responses_digest(cfg: Config) -> str:
    """The digest of the human-response file's rows ('none' without one): an input of every human figure.
    Of the rows as the analyses read them, in scene order, so that the same answers saved again with other
    line ends, a byte-order mark or in another order (a spreadsheet) are the same input and a rerun is still
    compared. A file that does not read (refused by every flow that reads it): its bytes' digest."""
    from tasks.responses import read_responses, responses_path
    path = responses_path(cfg)
    if not path.is_file():
        return "none"
    try:
        return store.recipe_digest({"human_responses": sorted(read_responses(path))})
    except (OSError, ValueError):  # UnicodeDecodeError is a ValueError
        return store.file_digest(path)


def _digest_or_none(path: Path) -> str:
    return store.file_digest(path) if path.is_file() else "none"


class Terminated(SystemExit):
    """SIGTERM (ray job stop, systemd, a pod's eviction) while a flow ran: its run ends KILLED."""


def flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten(v, key + "."))
        else:
            out[key] = list(v) if isinstance(v, tuple) else v
    return out


# MLflow is imported where a run is written, not with this module: it takes ~2 s to import, and every
# flow imports this module before checking what its keys name (files, the cluster), which waited for it.

def _params(d: dict) -> list:
    from mlflow.entities import Param
    return [Param(k, str(v)[:MAX_PARAM]) for k, v in flatten(d).items()]


def _metrics(d: dict, step: int = 0) -> list:
    from mlflow.entities import Metric
    now = int(time.time() * 1000)
    return [Metric(k, float(v), now, step) for k, v in d.items() if v is not None]


class FlowRun:
    """The parent run of one flow invocation. Use as a context manager; it ends FINISHED or FAILED."""

    def __init__(self, cfg: Config, flow: str, tags: dict | None = None, params: dict | None = None,
                 unread: tuple = (), config_digest: str | None = None):
        self.cfg, self.flow, self._extra_tags = cfg, flow, tags or {}
        # config_digest: the flow's own (e.g. tasks.experiment1.config_digest, without what it does not read)
        self._config_digest = config_digest or cfg.digest()
        # params: the flow's own options beside the config's keys; unread: config keys it refuses, left
        # out of the params so that a run does not show a value that played no part in it
        self._extra_params, self._unread = params or {}, set(unread)
        from mlflow.tracking import MlflowClient
        self.client = MlflowClient(tracking_uri(cfg))
        self._signal = None
        self._inputs: set[str] = set()

    def __enter__(self):
        # SIGTERM's handler first, then the run: a signal between the two would leave the run RUNNING
        self._handled = threading.current_thread() is threading.main_thread()  # signals reach it only
        if self._handled:
            def stop(signum, frame):
                self._signal = signum  # Ray turns an exception raised inside ray.wait/get into SystemExit(1)
                raise Terminated(128 + signum)
            self._sigterm = signal.signal(signal.SIGTERM, stop)
        try:
            self._create_run()
        except BaseException:
            self._restore()
            raise
        return self

    def _create_run(self):
        cfg, name = self.cfg, self.cfg.tracking.experiment or self.flow
        exp = self.client.get_experiment_by_name(name)
        if exp is None:
            artifacts = None
            if not tracking_uri(cfg).startswith(("http://", "https://")):
                artifacts = (Path(cfg.data_root) / "mlartifacts" / name).resolve().as_uri()
            self.experiment_id = self.client.create_experiment(name, artifact_location=artifacts)
        else:
            self.experiment_id = exp.experiment_id
        self.tags = {"flow": self.flow, "profile": cfg.profile, "config_digest": self._config_digest,
                     "human_responses_digest": responses_digest(cfg),
                     "published_results_digest": _digest_or_none(published_path()),
                     "trigger": "scheduled" if cfg.tracking.scheduled else "manual", **code_version(),
                     **self._extra_tags}
        run = self.client.create_run(self.experiment_id, run_name=f"{self.flow}-{cfg.profile}", tags=self.tags)
        self.run_id = run.info.run_id
        params = {k: v for k, v in flatten(cfg.to_dict()).items() if k not in self._unread}
        self.client.log_batch(self.run_id, params=_params({**params, **self._extra_params}))

    def _restore(self):
        if self._handled:  # None: a handler not set from Python, which cannot be put back; the default then
            signal.signal(signal.SIGTERM, signal.SIG_DFL if self._sigterm is None else self._sigterm)

    def __exit__(self, exc_type, exc, tb):
        self._restore()
        killed = self._signal is not None or (
            exc_type is not None and issubclass(exc_type, (Terminated, KeyboardInterrupt)))
        self.client.set_terminated(self.run_id, "KILLED" if killed else "FAILED" if exc_type else "FINISHED")
        if self._signal is not None and not isinstance(exc, Terminated):
            raise Terminated(128 + self._signal) from exc  # the signal's exit status, whatever Ray made of it
        return False

    def log_metrics(self, metrics: dict, step: int = 0):
        ms = _metrics(metrics, step)
        for i in range(0, len(ms), 900):  # log_batch takes at most 1000 entries
            self.client.log_batch(self.run_id, metrics=ms[i:i + 900])

    def set_tags(self, tags: dict):
        from mlflow.entities import RunTag
        self.client.log_batch(self.run_id, tags=[RunTag(k, str(v)) for k, v in tags.items()])

    def log_artifact(self, path: Path, artifact_path: str | None = None):
        self.client.log_artifact(self.run_id, str(path), artifact_path)

    def child(self, name: str, params: dict, metrics: dict | None = None, artifacts=(), tags: dict | None = None,
              metric_history: dict | None = None) -> str:
        """A finished child run: params, final metrics, optional per-step metric history {key: [values]}."""
        run = self.client.create_run(self.experiment_id, run_name=name, tags={
            "mlflow.parentRunId": self.run_id, "flow": self.flow, **(tags or {})})
        cid = run.info.run_id
        ms = _metrics(metrics or {})
        for key, values in (metric_history or {}).items():
            ms += [m for step, v in enumerate(values) for m in _metrics({key: v}, step)]
        self.client.log_batch(cid, params=_params(params))
        for i in range(0, len(ms), 900):
            self.client.log_batch(cid, metrics=ms[i:i + 900])
        for a in artifacts:
            self.client.log_artifact(cid, str(a))
        self.client.set_terminated(cid, "FINISHED")
        return cid

    def log_datasets(self, names):
        """The stimulus sets this run reads, as MLflow dataset inputs (the UI's 'Datasets used'; searchable
        as `datasets.name`, `datasets.digest`): the digest is the set's recipe, shard layout and size
        (dataset_fingerprint), the profile its size and stable share. MLflow's own record of an input,
        rather than a child run per set beside the cells and trainings. MLflow keeps one dataset per
        (experiment, name, digest), whose source is the folder of the first run that logged it; this
        run's own folder is the input's tag physcene.folder (a laptop and a cluster share one store)."""
        import json

        import pyarrow.parquet as pq
        from mlflow.entities import Dataset, DatasetInput, InputTag

        from tasks.stimuli import dataset_dir, dataset_files, dataset_fingerprint, read_dataset
        inputs = []
        for name in names:
            if name in self._inputs:  # one flow may read a set in several stages (paper)
                continue
            files = dataset_files(self.cfg, name)
            stable = read_dataset(self.cfg, name, ["stable"]).column("stable").to_pylist()
            profile = {"num_rows": len(stable), "n_stable": sum(stable), "shards": len(files)}
            folder = str(dataset_dir(self.cfg, name).resolve())
            inputs.append(DatasetInput(Dataset(name=name, digest=dataset_fingerprint(self.cfg, name),
                                               source_type="local", source=folder,
                                               schema=json.dumps({"mlflow_colspec": [
                                                   {"name": f.name, "type": str(f.type)}
                                                   for f in pq.read_schema(files[0])]}),
                                               profile=json.dumps(profile)),
                                       [InputTag("mlflow.data.context", "stimuli"),
                                        InputTag("physcene.folder", folder)]))
            self._inputs.add(name)
        if inputs:
            self.client.log_inputs(self.run_id, datasets=inputs)

    def previous_run(self, same=("config_digest", "human_responses_digest")):
        """The latest finished parent run of this flow with the same values of the tags `same`: the same
        science config and human-response file (for rerun comparison)."""
        match = " and ".join(f"tags.{t} = '{self.tags[t]}'" for t in same)
        runs = self.client.search_runs(
            [self.experiment_id],
            filter_string=f"tags.flow = '{self.flow}' and {match} and "
                          f"attributes.status = 'FINISHED' and attributes.run_id != '{self.run_id}'",
            order_by=["attributes.start_time DESC"], max_results=5)
        runs = [r for r in runs if "mlflow.parentRunId" not in r.data.tags]
        return runs[0] if runs else None


def flow_run(cfg: Config, flow: str, tags: dict | None = None, params: dict | None = None,
             unread: tuple = (), config_digest: str | None = None) -> FlowRun:
    return FlowRun(cfg, flow, tags, params, unread, config_digest)
