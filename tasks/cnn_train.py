"""One training of Experiment 2 on Ray Train: the worker loop (train, report a checkpoint, resume from
the latest, evaluate after the last epoch) and the driver's TorchTrainer run of it (tasks/cnn.py's
sweep calls fit_trial; cnn/ holds the networks and the SGD itself).
"""
from __future__ import annotations

import json
import os
import shutil
import socket
import tempfile
import time
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import ray
import ray.train
import ray.train.torch
import torch

from cnn.data import TrainStream, make_source, shard_sizes, subset_indices
from cnn.evaluate import predict
from cnn.networks import read_weights
from cnn.train import TrainSpec, new_model, new_optimizer, restore, state, train_epoch, unwrap
from conf import Config
from tasks import store
from tasks.cnn_plan import EVAL_SETS, Trial, cnn_dir, train_digest, train_spec, trial_digest
from tasks.runtime import cpu_model
from tasks.stimuli import dataset_files


# ------------------------------------------------------------------ the Ray Train worker

KERNEL_SETTINGS = ("ATEN_CPU_CAPABILITY", "ONEDNN_MAX_CPU_ISA")  # environment overrides of torch's kernels


def kernels(device) -> str:
    """What computes this worker's share of an epoch: the GPU's name, or torch's CPU instruction set, the
    CPU model (oneDNN picks its kernels by it, apart from torch's) and any override of either. Another
    kind gives other weights from the same seeds (README, determinism), so each epoch records it (read
    once per worker process, which stays on one machine)."""
    if device.type == "cuda":
        return f"cuda:{torch.cuda.get_device_name(device)}"
    overrides = "".join(f" {k}={os.environ[k]}" for k in KERNEL_SETTINGS if k in os.environ)
    return f"cpu:{torch.backends.cpu.get_cpu_capability()} {cpu_model()}{overrides}"


def every_worker(value: str, world: int) -> str:
    """`value` from every data-parallel worker, each kind once, ' | ' between them (a collective: every
    rank calls it). Each worker computes its share of every batch, so on a cluster of mixed nodes each
    rank's kernels shape the weights, not rank 0's alone. Over gloo, a group of its own where the
    workers' default is NCCL (GPUs: not run here)."""
    if world == 1 or not torch.distributed.is_initialized():
        return value
    dist = torch.distributed
    group = None if dist.get_backend() == "gloo" else dist.new_group(backend="gloo")
    seen = [None] * world
    dist.all_gather_object(seen, value, group=group)
    return " | ".join(sorted(set(seen)))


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
    pretrained = worker_weights(config["weights"], config["weights_digest"]) \
        if spec.network == "alexnet_pretrained" else None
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
    ran_on = every_worker(kernels(device), world)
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


def worker_weights(path: str, digest: str) -> dict:
    """The pretrained weights as this worker's node reads them. The driver checked its own copy, but on a
    cluster every node reads the path itself: a file missing there, or not the driver's, is named as that
    (read_weights would call a missing file unreadable, and another file would be trained from silently)."""
    where = f"cnn.pretrained_weights: {path} on node {socket.gethostname()}"
    if not Path(path).is_file():
        raise FileNotFoundError(f"{where}: no such file; put it on storage every node reads")
    here = store.file_digest(path)
    if here != digest:
        raise ValueError(f"{where}: not the driver's file (digest {here}, the driver's {digest}); put one copy "
                         "on storage every node reads")
    return read_weights(path)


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


# Two per-training helpers a local sweep has no use for, each an extra Python process costing seconds of
# CPU per training on a small machine: the cloud-preemption watcher and the Prometheus metrics callbacks.
# And the controller's poll of its workers every 0.5 s, not 2: it waits out an interval at each step of a
# training's start and end, ~3.5 s a training (a trivial fit took 16 s, 12.7 s with it; tests/test_cnn.py
# with test_paper.py 266 -> 208 s). A poll that outlasts it is carried over, not failed: Ray marks a
# worker dead only once its health check has hung for RAY_TRAIN_WORKER_HEALTH_CHECK_TIMEOUT_S (600 s).
RAY_TRAIN_ENV = {"RAY_TRAIN_ENABLE_PREEMPTION_WATCHER": "0", "RAY_TRAIN_METRICS_ENABLED": "0",
                 "RAY_TRAIN_HEALTH_CHECK_INTERVAL_S": "0.5"}


def ray_train_defaults():
    """Set RAY_TRAIN_ENV in the driver where the user has not set them (a user's value wins). Ray Train
    reads the metrics switch in the driver and passes the other two on to its controller."""
    for var, value in RAY_TRAIN_ENV.items():
        os.environ.setdefault(var, value)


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
              "weights_digest": store.file_digest(cfg.cnn.pretrained_weights) if cfg.cnn.pretrained_weights else "",
              "stop_after": stop_after, "checkpoint_steps": cfg.cnn.checkpoint_steps}
    name = f"{t.key}-{train_digest(cfg, t, spec, gpu)}"
    ray_train_defaults()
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
