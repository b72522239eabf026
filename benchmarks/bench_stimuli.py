"""Stimulus pipeline throughput against bare getCameraImage calls on the same scenes (one core), and the
projected cost of the paper's 200,000-image training pool on two cores (Ray, two workers).

    python benchmarks/bench_stimuli.py [--scenes 400] [--ray-scenes 1000] [--out benchmarks/results/stimuli.json]

Target (issue 2): pipeline >= 85% of bare rendering throughput; 200,000 images in < 30 min on 2 cores.
"""
from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

import pybullet as pb

from conf import config_from_argv
from ipe.camera import Camera
from ipe.render import TowerRenderer
from ipe.scenes import make_scene
from tasks.runtime import init_ray
from tasks.stimuli import camera_distribution, dataset_dir, dataset_specs, ensure_datasets, write_shard


def bare_render(scenes, cfg) -> float:
    """Seconds for the floor: place the blocks and call getCameraImage, nothing else."""
    r = TowerRenderer(cfg.world.block_size, cfg.render.shadows)
    mats = [Camera.from_record(s).pybullet_matrices() for s in scenes]
    size = cfg.render.image_size
    t0 = time.perf_counter()
    for s, (view, proj) in zip(scenes, mats):
        r.place_tower(s["block_x"], s["block_y"])
        pb.getCameraImage(size, size, view, proj, renderer=pb.ER_TINY_RENDERER, flags=pb.ER_NO_SEGMENTATION_MASK,
                          shadow=int(cfg.render.shadows), physicsClientId=r.client)
    dt = time.perf_counter() - t0
    r.close()
    return dt


def pipeline(spec, n, cfg) -> float:
    """Seconds for the real task body: sampling, rendering, PNG encoding and an atomic Parquet shard."""
    t0 = time.perf_counter()
    write_shard(spec, 0, n, cfg)
    return time.perf_counter() - t0


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", type=int, default=400)
    ap.add_argument("--ray-scenes", type=int, default=1000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default="benchmarks/results/stimuli.json")
    args = ap.parse_args()
    root = Path(tempfile.mkdtemp(prefix="bench-stimuli-"))
    try:
        cfg = config_from_argv([f"data_root={root}", f"stimuli.n_train={args.ray_scenes}", "stimuli.chunk_size=250",
                                "stimuli.datasets=[train]"])
        spec = dataset_specs(cfg)["train"]
        scenes = [make_scene(spec, i, cfg.seed, camera_distribution(cfg), cfg.world.offset_sd4)
                  for i in range(args.scenes)]
        bare, pipe = [], []
        for _ in range(args.repeats):  # interleaved, best of each: the machine's noise hits both alike
            bare.append(bare_render(scenes, cfg))
            pipe.append(pipeline(spec, args.scenes, cfg))
        shutil.rmtree(dataset_dir(cfg, "train"), ignore_errors=True)
        ratio = min(bare) / min(pipe)

        init_ray(cfg.ray)
        import ray
        ensure_datasets(cfg, progress=False)  # warm the workers (imports, sd tables), then time a fresh set
        shutil.rmtree(dataset_dir(cfg, "train"))
        t0 = time.perf_counter()
        ensure_datasets(cfg, progress=False)
        ray_s = time.perf_counter() - t0
        cpus = int(ray.cluster_resources().get("CPU", 1))
        nbytes = sum(p.stat().st_size for p in dataset_dir(cfg, "train").glob("part-*.parquet"))
        result = {
            "scenes_one_core": args.scenes,
            "bare_ms_per_image": 1e3 * min(bare) / args.scenes,
            "pipeline_ms_per_image": 1e3 * min(pipe) / args.scenes,
            "pipeline_over_bare_throughput": ratio,
            "target_ratio": 0.85,
            "ray_cpus": cpus,
            "ray_scenes": args.ray_scenes,
            "ray_images_per_s": args.ray_scenes / ray_s,
            "projected_200k_minutes": 200_000 / (args.ray_scenes / ray_s) / 60,
            "bytes_per_scene": nbytes / args.ray_scenes,
            "projected_200k_gb": nbytes / args.ray_scenes * 200_000 / 1e9,
        }
    finally:
        shutil.rmtree(root, ignore_errors=True)
    print(json.dumps(result, indent=2))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
