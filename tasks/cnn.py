"""Experiment 2's sweep on Ray Train: every (network, training size, subset) trains as its own TorchTrainer run.

The driver checks the config, plans the trainings and runs as many TorchTrainers at once as the cluster
holds (driver threads, each blocking in `fit()`; Ray places the workers). Each training reports a
checkpoint (at the first epoch end after every cnn.checkpoint_steps SGD steps, and after the last epoch)
under DATA_ROOT/cnn/ray/<training>; a killed sweep rerun with the same config gives
every unfinished training the same RunConfig(storage_path, name), so Ray Train hands it its latest
checkpoint and it resumes there. A finished training's record (history, predictions) is written by the
driver under DATA_ROOT/cnn/trials/ and is reused as is. Workers never log to MLflow; the driver does.
"""
from __future__ import annotations

import math
import shutil
import threading
from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import ray

from cnn.data import subset_indices
from cnn.evaluate import accuracy
from cnn.report import one_answer
from conf import Config
from tasks import store
from tasks.cnn_plan import (CNN_REVISION, EVAL_SETS, PRED_SCHEMA, Trial, cnn_dir, concurrency, plan,
                            pretrained_status, sizes, train_digest, train_spec, trained_predictions, trial_digest,
                            trial_paths, use_gpu)
from tasks.cnn_train import SNAPSHOT, fit_trial, kernels, resume_problem
from tasks.stimuli import read_dataset

# what to train is tasks/cnn_plan.py, one training tasks/cnn_train.py; this module is the sweep, and the
# names other modules use come from here
__all__ = ["CNN_REVISION", "EVAL_SETS", "PRED_SCHEMA", "SNAPSHOT", "Trial", "cnn_dir", "concurrency", "fit_trial",
           "kernels", "plan", "pool_labels", "pretrained_status", "record_trial", "resume_problem", "run_sweep",
           "sizes", "summarize", "train_digest", "train_spec", "train_stable_pct", "trained_predictions",
           "trial_digest", "trial_metrics", "trial_paths", "use_gpu", "write_reports"]


# ------------------------------------------------------------------ the driver: records, sweep, reports

def record_trial(cfg: Config, rec: dict) -> dict:
    """Write a finished training's predictions and summary (atomically), drop its Ray checkpoints."""
    t = rec["trial"]
    meta_path, pred_path = trial_paths(cfg, t, rec["digest"])
    p = rec["predictions"]
    n = p.num_rows
    p_fall = np.asarray(p.column("p_fall").to_pylist(), float)
    table = pa.table({"scene_id": p.column("scene_id"), "dataset": p.column("dataset"),
                      "model": [t.key] * n, "network": [t.network] * n, "train_size": [t.size] * n,
                      "subset": [t.subset] * n, "stable": p.column("stable"), "p_fall": p_fall,
                      "pred_fall": p_fall > 0.5}, schema=PRED_SCHEMA)
    store.write_parquet(table, pred_path)
    meta = {"key": t.key, "network": t.network, "train_size": t.size, "subset": t.subset, "digest": rec["digest"],
            "spec": rec["spec"].as_params(), "history": rec["history"], "fit_seconds": rec["fit_seconds"],
            "train_stable_pct": rec["train_stable_pct"], "metrics": trial_metrics(table)}
    store.write_json(meta, meta_path)
    if not cfg.cnn.keep_checkpoints:  # the snapshot first: a removal stopped half way leaves none to trust
        (rec["storage"] / SNAPSHOT).unlink(missing_ok=True)
        shutil.rmtree(rec["storage"], ignore_errors=True)
        shutil.rmtree(rec["storage"].with_name(rec["storage"].name + ".unusable"), ignore_errors=True)
    return meta


def pool_labels(cfg: Config) -> np.ndarray:
    """The training pool's `stable` labels in scene order (the one column read, not the images)."""
    return read_dataset(cfg, "train", ["stable"]).column("stable").to_numpy().astype(bool)


def train_stable_pct(cfg: Config, labels: np.ndarray, network: str, size: int, subset: int) -> float:
    """The share (%) of stable towers in a training subset. The subsets are drawn without regard to the
    label, so a small one is not half and half (from a half-stable pool, 50 +- 5% at 100 images), which
    shifts a network's bias between the stable and the unstable half of Table 2."""
    return 100.0 * float(labels[subset_indices(len(labels), size, cfg.seed, subset)].mean())


def trial_metrics(table: pa.Table) -> dict:
    """Accuracy (%) on every evaluation set: test_acc_all/stable/unstable, <set>_acc_all ..."""
    d = table.select(["dataset", "stable", "p_fall"]).to_pydict()
    ds, st, pf = np.array(d["dataset"]), np.array(d["stable"]), np.array(d["p_fall"])
    out = {}
    for name in EVAL_SETS:
        m = ds == name
        for k, v in accuracy(st[m], pf[m]).items():
            if not math.isnan(v):  # e.g. the boundary sets hold no unstable towers
                out[f"{name}_{k}"] = v
    return out


def run_sweep(cfg: Config, run=None, progress=print, stop_after: int | None = None) -> dict:
    """Every planned training, finished ones reused; each logged as an MLflow child of `run` (a FlowRun)."""
    trials, not_run = plan(cfg)
    gpu = use_gpu(cfg)
    width = concurrency(cfg, gpu)
    settings = {"device": "gpu" if gpu else "cpu", "concurrent_trainings": width, "n_trainings": len(trials)}
    if run is not None:
        run.set_tags({"cnn_device": settings["device"], "cnn_concurrency": width,
                      **{f"not_run.{k}": v for k, v in not_run.items()}})
        for net, reason in not_run.items():  # visible in the UI beside the trained ones
            run.child(f"{net}-not-run", {"network": net, "reason": reason}, tags={"status": "not_run",
                                                                               "reason": reason})
    records, todo = [], []
    for t in trials:
        meta_path, _ = trial_paths(cfg, t, trial_digest(cfg, t, train_spec(cfg, t), gpu))
        if meta_path.exists():
            records.append(store.read_json(meta_path))
        else:
            todo.append(t)
    progress(f"{len(trials)} trainings ({len(records)} already done), {width} at a time on {settings['device']}")
    labels = pool_labels(cfg)
    for meta in records:
        meta.setdefault("train_stable_pct", train_stable_pct(cfg, labels, meta["network"], meta["train_size"],
                                                             meta["subset"]))  # a record of before it was kept
        _log_child(cfg, run, meta, settings, reused=True)
    lock = threading.Lock()
    pool = ThreadPoolExecutor(max_workers=width)
    pending = {pool.submit(fit_trial, cfg, t, gpu, stop_after): t for t in todo}
    try:
        while pending:
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            for fut in done:
                t = pending.pop(fut)
                rec = fut.result()
                if rec["predictions"] is None:
                    continue  # stopped early on purpose (stop_after): nothing to record yet
                rec["train_stable_pct"] = train_stable_pct(cfg, labels, t.network, t.size, t.subset)
                with lock:
                    meta = record_trial(cfg, rec)
                    _log_child(cfg, run, meta, settings, reused=False)
                records.append(meta)
                m = meta["metrics"]
                progress(f"  {t.key:28s} test {m['test_acc_all']:5.1f}%  ({meta['fit_seconds']:.0f} s)")
    except BaseException as e:
        # A failed training stops the sweep: the queued ones never start (the running ones finish). A
        # SIGTERM or Ctrl-C stops the running ones too: ray.shutdown ends this driver's Ray Train
        # controllers. Before, leaving the pool waited for every queued training, recording none of them.
        # Every checkpoint stays, so a rerun resumes.
        pool.shutdown(wait=False, cancel_futures=True)
        if not isinstance(e, Exception):
            ray.shutdown()
        raise
    pool.shutdown()
    # in plan order, not in the order trainings happened to finish: a resumed sweep reports what an
    # uninterrupted one does (the same rows in the same order, the same float sums)
    order = {t.key: i for i, t in enumerate(trials)}
    records.sort(key=lambda meta: order[meta["key"]])
    return {"records": records, "not_run": not_run, "settings": settings}


def _log_child(cfg, run, meta: dict, settings: dict, reused: bool):
    if run is None:
        return
    hist = meta["history"]
    ran_on = sorted({h.get("kernels", "unknown") for h in hist})  # "unknown": a record of before it was kept
    params = {"network": meta["network"], "train_size": meta["train_size"], "subset": meta["subset"],
              "kernels": ",".join(ran_on),
              "digest": meta["digest"], "pool_size": cfg.stimuli.n_train, **meta["spec"],
              "num_workers": cfg.cnn.num_workers, "cpus_per_worker": cfg.cnn.cpus_per_worker,
              "cache_mb": cfg.cnn.cache_mb, "optimizer": "SGD", **settings}
    history = {k: [h[k] for h in hist] for k in ("train_loss", "train_acc", "lr", "clipped_frac", "images_per_s",
                                                   "epoch_seconds")}
    metrics = {**meta["metrics"], "fit_seconds": meta["fit_seconds"], "epochs_run": len(hist),
               "train_stable_pct": meta["train_stable_pct"]}
    run.child(meta["key"], params, metrics, tags={"status": "finished", "reused": str(reused).lower()},
              metric_history=history)


def summarize(records: list[dict]) -> dict:
    """Mean and sample sd (ddof 1; 0 for a single subset) over subsets per (network, size) of every metric,
    and the range of the subsets' stable share (train_stable_pct_min, _max)."""
    groups: dict = {}
    for r in records:
        groups.setdefault((r["network"], r["train_size"]), []).append(r)
    out = {}
    for (net, n), rs in sorted(groups.items()):
        ms = [r["metrics"] for r in rs]
        keys = ms[0].keys()
        stable = [r["train_stable_pct"] for r in rs]
        out[(net, n)] = {"n_models": len(ms), "n_one_answer": sum(one_answer(m) for m in ms),
                         "train_stable_pct_min": min(stable), "train_stable_pct_max": max(stable),
                         **{k: float(np.mean([m[k] for m in ms])) for k in keys},
                         **{f"{k}_sd": float(np.std([m[k] for m in ms], ddof=1)) if len(ms) > 1 else 0.0
                            for k in keys}}
    return out


def write_reports(cfg: Config, sweep: dict, published: dict) -> dict[str, Path]:
    """All predictions in one Parquet file, Tables 2 and 3 (CSV + Markdown) beside the paper's numbers,
    Figure 4 (PNG) and a JSON summary, under DATA_ROOT/reports/data_sweep/<config digest>/, as every
    flow's reports: two configs' sweeps never write into one folder. Returns the paths."""
    from cnn import report
    out = Path(cfg.data_root).resolve() / "reports" / "data_sweep" / cfg.digest()
    recs = sweep["records"]
    paths = {}
    parts = [pq.read_table(trial_paths(cfg, Trial(r["network"], r["train_size"], r["subset"]), r["digest"])[1])
             for r in recs]
    table = pa.concat_tables(parts) if parts else PRED_SCHEMA.empty_table()
    paths["predictions"] = store.write_parquet(table, out / "predictions.parquet")
    summary = summarize(recs)
    networks = list(cfg.cnn.networks)
    for name, rows in (("table2_cnn", report.table2(summary, networks, sweep["not_run"], published)),
                       ("table3_cnn", report.table3(summary, networks, sweep["not_run"], published))):
        paths[name + "_csv"] = store.write_text(report.to_csv(rows), out / f"{name}.csv")
        paths[name + "_md"] = store.write_text(report.to_markdown(rows), out / f"{name}.md")
    paths["figure4"] = store.write_bytes(report.figure4(summary, networks, sweep["not_run"], published),
                                         out / "figure4.png")
    paths["summary"] = store.write_json({"settings": sweep["settings"], "not_run": sweep["not_run"],
                                         "groups": [{"network": k[0], "train_size": k[1], **v}
                                                    for k, v in summary.items()]}, out / "summary.json")
    return paths
