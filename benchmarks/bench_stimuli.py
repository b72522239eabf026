"""Stimulus pipeline throughput against bare getCameraImage calls on the same scenes (one core), and the
projected cost of the paper's 200,000-image training pool on two cores (Ray, two workers).

    python benchmarks/bench_stimuli.py [--scenes 400] [--ray-scenes 1000] [--out benchmarks/results/stimuli.json]

Target (issue 2): pipeline >= 85% of bare rendering throughput; 200,000 images in < 30 min on 2 cores.
"Bare" is getCameraImage drawing the same scenes (field and tower). The pipeline paints the field
instead (ipe/render.py), so it is also compared with the getCameraImage call it makes, the tower alone.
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
from ipe.render import TowerRenderer
from ipe.scenes import make_scene
from tasks.runtime import init_ray
from tasks.stimuli import camera_distribution, dataset_dir, dataset_specs, ensure_datasets, write_shard
from tasks.store import write_json


def bare_render(renderer, scenes, cfg) -> float:
    """Seconds for the floor: place the blocks and call getCameraImage with the stimulus's own arguments,
    nothing else (no sampling, no copy of the pixels, no PNG, no Parquet)."""
    size = cfg.render.image_size
    mats = [s["camera"].pybullet_matrices() for s in scenes]
    t0 = time.perf_counter()
    for s, (view, proj) in zip(scenes, mats):
        renderer.place_tower(s["block_x"], s["block_y"])
        renderer.camera_image(view, proj, size, size, pb.ER_NO_SEGMENTATION_MASK)
    return time.perf_counter() - t0


def pipeline(spec, start, stop, cfg) -> float:
    """Seconds for the real task body: sampling, rendering, PNG encoding and an atomic Parquet shard."""
    t0 = time.perf_counter()
    write_shard(spec, start, stop, cfg)
    return time.perf_counter() - t0


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", type=int, default=400)
    ap.add_argument("--ray-scenes", type=int, default=1000)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", default="benchmarks/results/stimuli.json")
    args = ap.parse_args()
    root = Path(tempfile.mkdtemp(prefix="bench-stimuli-"))
    try:
        cfg = config_from_argv([f"data_root={root}", f"stimuli.n_train={args.ray_scenes}", "stimuli.chunk_size=250",
                                "stimuli.datasets=[train]"])
        spec = dataset_specs(cfg)["train"]
        scenes = [make_scene(spec, i, cfg.seed, camera_distribution(cfg), cfg.world.offset_sd4)
                  for i in range(args.scenes)]
        # Two floors: getCameraImage drawing the whole scene (field and tower), which is what rendering
        # these scenes costs with pybullet; and the call the pipeline makes, the tower alone, since the
        # pipeline paints the field (ipe/render.py): against it, the ratio is the pipeline's overhead.
        r = cfg.render
        drawn = TowerRenderer(cfg.world.block_size, r.shadows, r.walls, painted_field=False)
        tower_only = TowerRenderer(cfg.world.block_size, r.shadows, r.walls)
        # Interleaved in chunks of 50 scenes, best of the repeats per chunk: the machine's slow spells
        # (a shared host) then hit all three alike. A 50-scene shard is conservative: real shards are larger.
        chunks = [(a, min(a + 50, args.scenes)) for a in range(0, args.scenes, 50)]
        times = {k: {c: [] for c in chunks} for k in ("drawn", "tower_only", "pipeline")}
        for _ in range(args.repeats):
            for a, b in chunks:
                times["drawn"][a, b].append(bare_render(drawn, scenes[a:b], cfg))
                times["tower_only"][a, b].append(bare_render(tower_only, scenes[a:b], cfg))
                times["pipeline"][a, b].append(pipeline(spec, a, b, cfg))
        drawn.close()
        tower_only.close()
        shutil.rmtree(dataset_dir(cfg, "train"), ignore_errors=True)
        best = {k: sum(map(min, v.values())) for k, v in times.items()}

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
            "bare_ms_per_image": 1e3 * best["drawn"] / args.scenes,
            "pipeline_ms_per_image": 1e3 * best["pipeline"] / args.scenes,
            "pipeline_over_bare_throughput": best["drawn"] / best["pipeline"],
            "target_ratio": 0.85,
            "tower_only_call_ms_per_image": 1e3 * best["tower_only"] / args.scenes,
            "pipeline_over_tower_only_call": best["tower_only"] / best["pipeline"],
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
    write_json(result, Path(args.out))  # atomic: project_paper.py reads it


if __name__ == "__main__":
    main()
