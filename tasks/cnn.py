"""Experiment 2 on Ray Train: every (network, training size, subset) trains as its own TorchTrainer run.

The driver checks the config, plans the trainings and runs as many TorchTrainers at once as the cluster
holds (driver threads, each blocking in `fit()`; Ray places the workers). Each training reports a
checkpoint (at the first epoch end after every cnn.checkpoint_steps SGD steps, and after the last epoch)
under DATA_ROOT/cnn/ray/<training>; a killed sweep rerun with the same config gives
every unfinished training the same RunConfig(storage_path, name), so Ray Train hands it its latest
checkpoint and it resumes there. A finished training's record (history, predictions) is written by the
driver under DATA_ROOT/cnn/trials/ and is reused as is. Workers never log to MLflow; the driver does.
"""
from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
import threading
import time
from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import ray
import ray.train
import ray.train.torch
import torch

from cnn.data import TrainStream, batches_per_epoch, make_source, shard_sizes, subset_indices
from cnn.evaluate import accuracy, predict
from cnn.networks import AlexNet, load_pretrained, read_weights
from cnn.report import one_answer
from cnn.train import TrainSpec, epochs_for, new_model, new_optimizer, restore, state, train_epoch, unwrap
from conf import Config, ConfigError
from tasks import store
from tasks.runtime import cpu_model
from tasks.stimuli import dataset_files, pixels_fingerprint, read_dataset

# Bumped whenever a change can alter trained weights or predictions, so stored trainings are not reused
# across it (1: world size, threads, device and the weights file's content joined the training's digest;
# 2: workers share every batch instead of each taking whole batches, the shuffle in fixed windows of the
# subset instead of by shard, dropout seeded per worker, the adaptive pool as matmuls, the device used).
CNN_REVISION = 2
EVAL_SETS = ("test", "boundary_vi1", "boundary_vi2", "boundary_vi3", "boundary_vi4", "boundary_unstable",
             "transfer3", "transfer5")
PRED_SCHEMA = pa.schema([("scene_id", pa.string()), ("dataset", pa.string()), ("model", pa.string()),
                         ("network", pa.string()), ("train_size", pa.int64()), ("subset", pa.int32()),
                         ("stable", pa.bool_()), ("p_fall", pa.float64()), ("pred_fall", pa.bool_())])


@dataclass(frozen=True)
class Trial:
    network: str
    size: int
    subset: int

    @property
    def key(self) -> str:
        return f"{self.network}-n{self.size}-s{self.subset}"


# ------------------------------------------------------------------ config and plan (before any compute)

def sizes(cfg: Config) -> list[int]:
    if cfg.cnn.num_workers > cfg.cnn.batch_size:
        raise ConfigError(f"cnn.num_workers: {cfg.cnn.num_workers} workers share each batch of {cfg.cnn.batch_size} "
                          f"images (cnn.batch_size), so some would have none; use at most {cfg.cnn.batch_size} "
                          "workers or a larger cnn.batch_size")
    out = []
    for i, s in enumerate(cfg.cnn.sizes):
        if s != int(s):
            raise ConfigError(f"cnn.sizes[{i}]: a training size must be a whole number, got {s!r}")
        if s > cfg.stimuli.n_train:
            raise ConfigError(f"cnn.sizes[{i}]: {int(s)} is larger than the training pool "
                              f"(stimuli.n_train = {cfg.stimuli.n_train})")
        out.append(int(s))
    return sorted(out)  # a size listed twice is a config error already


def pretrained_status(cfg: Config) -> str | None:
    """None when the pretrained AlexNet can run; else (no file given) the reason it is not run. A file
    named but missing, or not an AlexNet state dict, is an error, raised here before any training."""
    path = cfg.cnn.pretrained_weights
    if not path:
        return "not run: cnn.pretrained_weights is '' (no ImageNet AlexNet weights file given; nothing is downloaded)"
    if not Path(path).is_file():
        why = "is not a file" if Path(path).exists() else "does not exist"
        raise ConfigError(f"cnn.pretrained_weights: {path} {why} (a torchvision-format AlexNet state "
                          "dict; nothing is downloaded; '' skips the pretrained AlexNet)")
    try:
        load_pretrained(AlexNet(), read_weights(path))
    except Exception as e:  # noqa: BLE001 - any unreadable file is the same config error
        raise ConfigError(f"cnn.pretrained_weights: {path} is not a usable AlexNet state dict "
                          f"({type(e).__name__}: {e})") from None
    return None


def plan(cfg: Config) -> tuple[list[Trial], dict[str, str]]:
    """The trainings to run, and the networks not run with their reason."""
    ns = sizes(cfg)
    not_run = {}
    if "alexnet_pretrained" in cfg.cnn.networks:
        reason = pretrained_status(cfg)
        if reason:
            not_run["alexnet_pretrained"] = reason
    trials = [Trial(net, n, k) for net in cfg.cnn.networks if net not in not_run for n in ns
              for k in range(1 if n == cfg.stimuli.n_train else cfg.cnn.subsets)]
    return trials, not_run


def train_spec(cfg: Config, t: Trial) -> TrainSpec:
    c = cfg.cnn
    lr = {"lenet": c.lr_lenet, "alexnet": c.lr_alexnet, "alexnet_pretrained": c.lr_finetune}[t.network]
    epochs = epochs_for(t.size, c.batch_size, c.epochs, c.min_steps)
    return TrainSpec(network=t.network, image_size=c.lenet_size if t.network == "lenet" else c.alexnet_size,
                     lr=lr, momentum=c.momentum, weight_decay=c.weight_decay, batch_size=c.batch_size,
                     epochs=epochs, warmup_steps=c.warmup_steps, clip_norm=c.clip_norm, augment=c.augment,
                     seed_parts=(cfg.seed, t.network, t.size, t.subset), lr_schedule=c.lr_schedule,
                     total_steps=epochs * batches_per_epoch(t.size, c.batch_size))


def use_gpu(cfg: Config) -> bool:
    """Whether the trainings run on GPUs, for this Ray cluster; a ConfigError if it cannot hold one
    training's workers (Ray Train would wait for them for ever, after the stimuli were made)."""
    c, res = cfg.cnn, ray.cluster_resources()
    gpus, cpus = res.get("GPU", 0), res.get("CPU", 0)
    if c.device == "gpu" and gpus < c.num_workers:
        raise ConfigError(f"cnn.device: 'gpu' asks for {c.num_workers} GPU(s) per training, "
                          f"the Ray cluster has {gpus:g}")
    if c.num_workers * c.cpus_per_worker > cpus:
        raise ConfigError(f"cnn.num_workers, cnn.cpus_per_worker: a training takes {c.num_workers} x "
                          f"{c.cpus_per_worker} = {c.num_workers * c.cpus_per_worker} CPUs, the Ray cluster has "
                          f"{cpus:g}; lower either")
    return c.device != "cpu" and gpus >= c.num_workers


def concurrency(cfg: Config, gpu: bool) -> int:
    """Trainings at once: as many worker groups as the cluster holds."""
    res = ray.cluster_resources()
    if gpu:
        return max(1, int(res.get("GPU", 0)) // cfg.cnn.num_workers)
    return max(1, int(res.get("CPU", 1)) // (cfg.cnn.num_workers * cfg.cnn.cpus_per_worker))


def train_digest(cfg: Config, t: Trial, spec: TrainSpec, gpu: bool) -> str:
    """What the trained weights depend on: the spec, the pool, the workers that share the batches, the
    device they use (`gpu`, resolved from cnn.device: the same arithmetic gives the same bits) and on a CPU
    their threads (torch's sums split over them), the weights file's content. Not cnn.cache_mb: a cached or
    streamed subset gives the same batches (tested). Names the Ray Train run, so an interrupted training
    resumes even if the evaluation sets changed meanwhile, and never on another kind of device."""
    c = cfg.cnn
    recipe = {"spec": spec.as_params(), "trial": [t.network, t.size, t.subset],
              "pool": pixels_fingerprint(cfg, "train"), "revision": CNN_REVISION,
              "workers": [c.num_workers, "gpu"] if gpu else [c.num_workers, c.cpus_per_worker, "cpu"],
              "weights": store.file_digest(c.pretrained_weights) if t.network == "alexnet_pretrained" else ""}
    return store.recipe_digest(recipe, 12)


def trial_digest(cfg: Config, t: Trial, spec: TrainSpec, gpu: bool) -> str:
    """What a training's record depends on: its weights and the evaluation sets."""
    recipe = {"train": train_digest(cfg, t, spec, gpu), "eval": {n: pixels_fingerprint(cfg, n) for n in EVAL_SETS}}
    return store.recipe_digest(recipe, 12)


def trained_predictions(cfg: Config, t: Trial) -> Path | None:
    """The stored predictions of training `t` under this config: of the device this cluster would train on
    (the CPU when Ray is not running), else of the other one; None if neither has been trained."""
    spec = train_spec(cfg, t)
    first = use_gpu(cfg) if ray.is_initialized() else False
    for gpu in (first, not first):
        path = trial_paths(cfg, t, trial_digest(cfg, t, spec, gpu))[1]
        if path.exists():
            return path
    return None


def cnn_dir(cfg: Config) -> Path:
    return (Path(cfg.data_root) / "cnn").resolve()


# ------------------------------------------------------------------ the Ray Train worker

KERNEL_SETTINGS = ("ATEN_CPU_CAPABILITY", "ONEDNN_MAX_CPU_ISA")  # environment overrides of torch's kernels


def kernels(device) -> str:
    """What computed an epoch on rank 0: the GPU's name, or torch's CPU instruction set, the CPU model
    (oneDNN picks its kernels by it, apart from torch's) and any override of either. Another kind gives
    other weights from the same seeds (README, determinism), so each epoch records it (read once per
    worker process, which stays on one machine)."""
    if device.type == "cuda":
        return f"cuda:{torch.cuda.get_device_name(device)}"
    overrides = "".join(f" {k}={os.environ[k]}" for k in KERNEL_SETTINGS if k in os.environ)
    return f"cpu:{torch.backends.cpu.get_cpu_capability()} {cpu_model()}{overrides}"


def train_loop(config: dict):
    """One training on one Ray Train worker: resume from the latest checkpoint if any, report metrics each
    epoch and a checkpoint as the module docstring says, and after the last epoch (rank 0) predict on
    every evaluation set into that checkpoint."""
    torch.set_num_threads(config["threads"])
    # Kernels with a fixed order of sums, so a resumed training repeats an uninterrupted one on a GPU too
    # (cuDNN and cuBLAS pick non-deterministic ones otherwise; cuBLAS needs the workspace setting).
    # warn_only: an op with no deterministic CUDA kernel (torch's list names NLLLoss) warns, naming
    # itself, instead of stopping the training; no GPU was at hand to check that none of ours is one.
    os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
    torch.use_deterministic_algorithms(True, warn_only=True)
    ctx = ray.train.get_context()
    rank, world = ctx.get_world_rank(), ctx.get_world_size()
    spec = TrainSpec(**{**config["spec"], "seed_parts": tuple(config["spec"]["seed_parts"])})
    device = ray.train.torch.get_device() if config["use_gpu"] else torch.device("cpu")
    pretrained = read_weights(config["weights"]) if spec.network == "alexnet_pretrained" else None
    model = new_model(spec, pretrained).to(device)  # before the optimizer: its restored state follows the weights
    opt = new_optimizer(spec, model)
    first, step, history = 0, 0, []
    ckpt = ray.train.get_checkpoint()
    if ckpt:
        with ckpt.as_directory() as d:
            saved = torch.load(Path(d) / "state.pt", map_location="cpu", weights_only=False)
            first, step, history = restore(model, opt, saved)
    model = ray.train.torch.prepare_model(model) if world > 1 or config["use_gpu"] else model
    stream = TrainStream(make_source(config["train_files"], config["indices"]), spec.image_size, spec.batch_size,
                         spec.seed_parts, spec.augment, config["cache_mb"], rank=rank, world=world)
    last = spec.epochs - 1 if config.get("stop_after") is None else min(spec.epochs - 1, config["stop_after"])
    epochs = list(range(first, last + 1)) or ([spec.epochs - 1] if first >= spec.epochs else [])
    last_saved = step
    ran_on = kernels(device)
    for epoch in epochs:
        if epoch >= first:  # (an already finished run only re-reports its last epoch)
            stream.set_epoch(epoch)
            metrics, step = train_epoch(spec, model, opt, stream, epoch, step, device, rank, world)
            history.append({"epoch": epoch, **metrics, "kernels": ran_on})
        # Checkpoints every `checkpoint_steps` (at an epoch's end) and at the end: a 100-image set has
        # hundreds of tiny epochs, and an AlexNet checkpoint (weights + momentum) is ~460 MB.
        if step - last_saved < config["checkpoint_steps"] and epoch not in (last, spec.epochs - 1):
            ray.train.report({**history[-1], "finished": False})
            continue
        last_saved = step
        with tempfile.TemporaryDirectory() as d:
            checkpoint = None
            if rank == 0:
                torch.save(state(model, opt, epoch, step, history), Path(d) / "state.pt")  # loaded onto the CPU
                if epoch == spec.epochs - 1:
                    # the bare module: a DDP wrapper would wait for the other ranks' buffer broadcast
                    evaluate_into(unwrap(model), config["eval_files"], spec.image_size, device, Path(d))
                checkpoint = ray.train.Checkpoint.from_directory(d)
            ray.train.report({**history[-1], "finished": epoch == spec.epochs - 1}, checkpoint=checkpoint)


def evaluate_into(model, eval_files: dict, image_size: int, device, folder: Path):
    cols = {"dataset": [], "scene_id": [], "stable": [], "p_fall": []}
    for name, files in eval_files.items():
        out = predict(model, make_source(files), image_size, device=device)
        cols["dataset"] += [name] * len(out["scene_id"])
        cols["scene_id"] += out["scene_id"]
        cols["stable"] += out["stable"].tolist()
        cols["p_fall"] += out["p_fall"].tolist()
    pq.write_table(pa.table(cols), folder / "predictions.parquet")


SNAPSHOT = "checkpoint_manager_snapshot.json"  # Ray Train's list of a run's checkpoints, read to resume it


def resume_problem(folder: Path) -> str | None:
    """Why Ray Train cannot resume the run stored in `folder`; None when it can or there is nothing to
    resume. Ray rewrites its snapshot in place (no rename), so a kill can leave it cut short, and a
    cleanup stopped half way can leave it naming a deleted checkpoint. Ray refuses either, on every later
    fit under the run's name, so every later sweep. (A snapshot of another Ray version that parses, Ray
    2.61 resumes: not a problem here.)"""
    snap = folder / SNAPSHOT
    if not snap.exists():
        return None
    try:
        state = json.loads(snap.read_text())
        names = [r["checkpoint_dir_name"] for r in state["checkpoint_results"]]
    except (OSError, ValueError, KeyError, TypeError) as e:
        return f"its {SNAPSHOT} is unreadable ({type(e).__name__}: {e})"
    gone = [n for n in names if not (folder / n / "state.pt").is_file()]
    return f"its checkpoint {gone[0]} is gone" if gone else None


def fit_trial(cfg: Config, t: Trial, gpu: bool, stop_after: int | None = None) -> dict:
    """Fit (or resume) one training with a TorchTrainer; returns its record (without MLflow)."""
    spec = train_spec(cfg, t)
    digest = trial_digest(cfg, t, spec, gpu)
    pool = dataset_files(cfg, "train")
    indices = subset_indices(sum(shard_sizes(pool)), t.size, cfg.seed, t.subset)
    # absolute paths: Ray Train runs the workers in their own trial directory
    config = {"spec": spec.as_params(), "train_files": [str(p.resolve()) for p in pool], "indices": indices.tolist(),
              "eval_files": {n: [str(p.resolve()) for p in dataset_files(cfg, n)] for n in EVAL_SETS},
              "cache_mb": cfg.cnn.cache_mb, "threads": cfg.cnn.cpus_per_worker, "use_gpu": gpu,
              "weights": str(Path(cfg.cnn.pretrained_weights).resolve()) if cfg.cnn.pretrained_weights else "",
              "stop_after": stop_after, "checkpoint_steps": cfg.cnn.checkpoint_steps}
    name = f"{t.key}-{train_digest(cfg, t, spec, gpu)}"
    # Two per-training helpers a local sweep has no use for, each an extra Python process costing seconds of
    # CPU per training on a small machine: the cloud-preemption watcher and the Prometheus metrics
    # callbacks. Set in the driver (Ray Train propagates the first to its controller); a user's value wins.
    for var in ("RAY_TRAIN_ENABLE_PREEMPTION_WATCHER", "RAY_TRAIN_METRICS_ENABLED"):
        os.environ.setdefault(var, "0")
    folder = cnn_dir(cfg) / "ray" / name
    why = resume_problem(folder)
    if why:  # start again: the same numbers as a resumed training, only later
        aside = folder.with_name(folder.name + ".unusable")
        shutil.rmtree(aside, ignore_errors=True)
        folder.rename(aside)
        print(f"{t.key}: cannot resume the stored training ({why}); training from the start (kept in {aside})")
    trainer = ray.train.torch.TorchTrainer(
        train_loop, train_loop_config=config,
        scaling_config=ray.train.ScalingConfig(num_workers=cfg.cnn.num_workers, use_gpu=gpu,
                                               resources_per_worker={"CPU": cfg.cnn.cpus_per_worker}),
        run_config=ray.train.RunConfig(storage_path=str(cnn_dir(cfg) / "ray"), name=name,
                                       checkpoint_config=ray.train.CheckpointConfig(num_to_keep=1)))
    t0 = time.perf_counter()
    result = trainer.fit()
    seconds = time.perf_counter() - t0
    with result.checkpoint.as_directory() as d:
        saved = torch.load(Path(d) / "state.pt", map_location="cpu", weights_only=False)  # a GPU's, on any driver
        preds = pq.read_table(Path(d) / "predictions.parquet") if (Path(d) / "predictions.parquet").exists() else None
    return {"trial": t, "spec": spec, "digest": digest, "name": name, "history": saved["history"],
            "weights": saved["model"], "predictions": preds, "fit_seconds": seconds,
            "storage": cnn_dir(cfg) / "ray" / name}


# ------------------------------------------------------------------ the driver: records, sweep, reports

def trial_paths(cfg: Config, t: Trial, digest: str) -> tuple[Path, Path]:
    base = cnn_dir(cfg) / "trials" / f"{t.key}-{digest}"
    return base.with_suffix(".json"), base.with_suffix(".parquet")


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
