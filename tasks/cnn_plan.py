"""What Experiment 2's sweep trains, checked before any compute: the trainings (network, size, subset),
their settings and the digests that name what a training's weights depend on.

tasks/cnn.py runs them (tasks/cnn_train.py is one training on Ray Train) and writes their records.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa
import ray

from cnn.data import batches_per_epoch
from cnn.networks import AlexNet, load_pretrained, read_weights
from cnn.train import TrainSpec, epochs_for
from conf import Config, ConfigError
from tasks import store
from tasks.stimuli import pixels_fingerprint


# Bumped whenever a change can alter trained weights or predictions, so stored trainings are not reused
# across it (1: world size, threads, device and the weights file's content joined the training's digest;
# 2: workers share every batch instead of each taking whole batches, the shuffle in fixed windows of the
# subset instead of by shard, dropout seeded per worker, the adaptive pool as matmuls, the device used).
CNN_REVISION = 2
EVAL_SETS = ("test", "boundary_vi1", "boundary_vi2", "boundary_vi3", "boundary_vi4", "boundary_unstable",
             "transfer3", "transfer4", "transfer5")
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
        # a KeyError's str() is its message in quotes, escaped again
        detail = e.args[0] if isinstance(e, KeyError) and e.args else e
        raise ConfigError(f"cnn.pretrained_weights: {path} is not a usable AlexNet state dict "
                          f"({type(e).__name__}: {detail})") from None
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


def trained_predictions(cfg: Config, t: Trial) -> tuple[Path, str] | None:
    """The stored predictions of training `t` under this config and the device that trained it ('cpu' or
    'gpu'): of the device this cluster would train on (the CPU when Ray is not running), else of the
    other one; None if neither has been trained."""
    spec = train_spec(cfg, t)
    first = use_gpu(cfg) if ray.is_initialized() else False
    for gpu in (first, not first):
        path = trial_paths(cfg, t, trial_digest(cfg, t, spec, gpu))[1]
        if path.exists():
            return path, "gpu" if gpu else "cpu"
    return None


def cnn_dir(cfg: Config) -> Path:
    return (Path(cfg.data_root) / "cnn").resolve()


def trial_paths(cfg: Config, t: Trial, digest: str) -> tuple[Path, Path]:
    base = cnn_dir(cfg) / "trials" / f"{t.key}-{digest}"
    return base.with_suffix(".json"), base.with_suffix(".parquet")
