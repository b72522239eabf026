"""LeNet training throughput under Ray Train (TorchTrainer, one worker) against a plain PyTorch loop on the
same images, same spec, same thread count, measured in the same run, interleaved.

    python benchmarks/bench_cnn.py [--images 1000] [--epochs 3] [--repeats 3] [--out benchmarks/results/cnn.json]

Throughput is images per second of each epoch after the first (the first also decodes the training set
into the cache), the same in-loop measurement in both; the ratio uses the best and the median epoch of each
(the machine is shared, so single epochs are noisy). Ray's fixed cost per training (controller, worker
start, checkpoints, evaluation) is reported apart, as wall-clock seconds. Target (issue 6): Ray Train
throughput within 10% of the plain loop.
"""
from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from cnn.data import TrainStream, make_source, shard_sizes, subset_indices
from cnn.train import fit
from conf import config_from_argv
from tasks import cnn as tcnn
from tasks import store
from tasks.runtime import init_ray
from tasks.stimuli import dataset_files, ensure_datasets


def steady(history) -> list[float]:
    """Images/s of each epoch after the first."""
    return [h["images_per_s"] for h in (history[1:] or history)]


def plain(cfg, trial):
    spec = tcnn.train_spec(cfg, trial)
    pool = dataset_files(cfg, "train")
    torch.set_num_threads(cfg.cnn.cpus_per_worker)
    stream = TrainStream(make_source(pool, subset_indices(sum(shard_sizes(pool)), trial.size, cfg.seed, 0)),
                         spec.image_size, spec.batch_size, spec.seed_parts, spec.augment, cfg.cnn.cache_mb)
    t0 = time.perf_counter()
    _, hist = fit(spec, stream)
    return steady(hist), time.perf_counter() - t0


def on_ray(cfg, trial):
    shutil.rmtree(tcnn.cnn_dir(cfg) / "ray", ignore_errors=True)  # a fresh run, not a resumed one
    rec = tcnn.fit_trial(cfg, trial, gpu=False)
    return steady(rec["history"]), rec["fit_seconds"]


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--images", type=int, default=1000)
    ap.add_argument("--epochs", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--image-size", type=int, default=256, help="stimulus size rendered (LeNet sees 64 px)")
    ap.add_argument("--out", default="benchmarks/results/cnn.json")
    args = ap.parse_args()
    root = Path(tempfile.mkdtemp(prefix="bench-cnn-"))
    try:
        cfg = config_from_argv([f"data_root={root}", f"stimuli.n_train={args.images}", "stimuli.n_test=20",
                                "stimuli.n_boundary=2", "stimuli.n_transfer=4", "stimuli.chunk_size=250",
                                f"render.image_size={args.image_size}", "render.view_size=16",
                                "cnn.networks=[lenet]", f"cnn.sizes=[{args.images}]", f"cnn.epochs={args.epochs}",
                                "cnn.min_steps=0", f"cnn.cpus_per_worker={args.threads}"])
        init_ray(cfg.ray)
        ensure_datasets(cfg, ["train", *tcnn.EVAL_SETS], progress=False)
        trial = tcnn.Trial("lenet", args.images, 0)
        runs = {"plain": [], "ray": []}
        for _ in range(args.repeats):  # interleaved: the shared machine's noise hits both alike
            runs["plain"].append(plain(cfg, trial))
            runs["ray"].append(on_ray(cfg, trial))
        # The machine is shared: each epoch is one throughput sample; best and median over all of a mode's.
        per = {k: [x for v in vs for x in v[0]] for k, vs in runs.items()}
        wall = {k: [v[1] for v in vs] for k, vs in runs.items()}
        result = {
            "network": "lenet", "input_px": cfg.cnn.lenet_size, "stimulus_px": args.image_size,
            "images": args.images, "epochs": args.epochs, "batch_size": cfg.cnn.batch_size, "threads": args.threads,
            "repeats": args.repeats, "plain_epoch_images_per_s": per["plain"], "ray_epoch_images_per_s": per["ray"],
            "plain_wall_s": wall["plain"], "ray_wall_s": wall["ray"],
            "ray_over_plain_throughput_best": max(per["ray"]) / max(per["plain"]),
            "ray_over_plain_throughput_median": float(np.median(per["ray"]) / np.median(per["plain"])),
            "ray_fixed_overhead_s": float(np.median(wall["ray"]) - np.median(wall["plain"])),
            "load_average_1min_at_end": os.getloadavg()[0],
            "target_ratio": 0.9,
        }
        store.write_json(result, Path(args.out))
        for k, v in result.items():
            print(f"{k:34s} {v}")
    finally:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
