"""Benchmark of the IPE's Bayesian vision (not part of pytest).

  .venv/bin/python benchmarks/bench_vision.py [--towers 200] [--naive-steps 150] [--accuracy 100]

1. Silhouette agreement: the numpy hypothesis renderer against pybullet TinyRenderer on random towers
   (2..6 blocks) at the working resolution: mask IoU against its segmentation mask and against the
   mask read from its RGB image.
2. Speed on one core (BLAS pinned to one thread): 5,000 MH steps on one scene (a batch of one chain)
   and per scene when 64 scenes' chains run together (--batch-steps fewer: extrapolated); a naive sampler that renders every proposal
   with pybullet getCameraImage runs --naive-steps steps in the same process and its per-step cost
   is extrapolated to 5,000 steps. Two processes of a 64-scene batch each against one (the vision stage's
   two Ray tasks on 2 cores), and from that the projected cost of the 1,000-scene test set on 2 cores.
3. Accuracy (--accuracy N scenes per set): 4-block balanced test-like towers (offset sd 0.29) and
   3-/5-block transfer-like towers (the balancing sd): median horizontal error of the posterior mean
   per block (blocks above the bottom one, which is fixed at the origin), share of scenes whose
   posterior number of blocks is right, acceptance rates per move type; at the defaults (`accuracy`)
   and with the views pooled to 64 px, the default before 2026-12-15 (`accuracy_pooled_64`).
Writes benchmarks/results/vision.json and prints it.
"""
from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # one core: before numpy loads BLAS
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import multiprocessing as mp  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from ipe.camera import fixed_views  # noqa: E402
from ipe.mh import MOVES, Proposals, run_chains  # noqa: E402
from ipe.render import TowerRenderer  # noqa: E402
from ipe.silhouette import SilhouetteRenderer, tower_masks  # noqa: E402
from ipe.vision import (VisionParams, blur, blur_matrix, block_mask_from_rgb, infer_towers,  # noqa: E402
                        observation_from_rgb, posterior_mean, posterior_n)
from ipe.world import offset_sd_for, sample_labelled_tower, sample_tower  # noqa: E402

CAMS = fixed_views(45.0)
PARAMS = VisionParams()  # the config defaults: 5000 steps, the 128-px views at their own size, blur 2
# The earlier default, kept for comparison: the views pooled to 64 px, hypotheses 0/1 at the pooled centres
POOLED_64 = VisionParams(resolution=64, pool=2)


def iou(a, b):
    return float((a & b).sum() / max(1, (a | b).sum()))


def silhouette_agreement(renderer, n_towers, width, seed=0):
    rng = np.random.default_rng(seed)
    sil = SilhouetteRenderer(CAMS, width)
    seg_iou, rgb_iou, exact = [], [], 0
    for _ in range(n_towers):
        n = int(rng.integers(2, 7))
        bx, by = sample_tower(rng, n, offset_sd_for(n) if n > 1 else 0.3)
        masks = tower_masks(sil, bx, by)
        for v, cam in enumerate(CAMS):
            rgb, seg = renderer.render(bx, by, cam, width, segmentation=True)
            seg_iou.append(iou(masks[v], seg))
            rgb_iou.append(iou(masks[v], block_mask_from_rgb(rgb)))
            exact += bool(np.array_equal(masks[v], seg))
    return {"width": width, "towers": n_towers, "images": len(seg_iou),
            "iou_vs_segmentation_min": min(seg_iou), "iou_vs_segmentation_mean": float(np.mean(seg_iou)),
            "iou_vs_rgb_mask_min": min(rgb_iou), "iou_vs_rgb_mask_mean": float(np.mean(rgb_iou)),
            "pixel_identical_fraction": exact / len(seg_iou)}


class PybulletLikelihood:
    """The naive baseline: the same likelihood, each hypothesis rendered by TinyRenderer."""

    def __init__(self, renderer, observations, params):
        self.r, self.p = renderer, params
        self.K = blur_matrix(params.resolution, params.blur_sigma)
        self.obs_blur = blur(np.asarray(observations, np.float32), self.K)

    def __call__(self, X, n):
        out = np.empty(len(n))
        for c in range(len(n)):
            masks = np.stack([self.r.render(X[c, :n[c], 0], X[c, :n[c], 1], cam, self.p.resolution,
                                            segmentation=True)[1] for cam in CAMS])
            d = blur(masks, self.K) - self.obs_blur[c]
            out[c] = -0.5 * float((d * d).sum()) / self.p.pixel_sd ** 2
        return out


def observe(renderer, towers, params=None):
    p = params or PARAMS
    return np.stack([observation_from_rgb([renderer.render(bx, by, c, p.resolution * p.pool) for c in CAMS],
                                          p.resolution) for bx, by in towers])


def speed(renderer, naive_steps, batch_steps):
    rng = np.random.default_rng(1)
    towers = [sample_labelled_tower(rng, 4, 0.29, bool(i % 2)) for i in range(64)]
    obs = observe(renderer, towers)
    t = time.perf_counter()
    infer_towers(obs[:1], CAMS, PARAMS, [np.random.default_rng(0)])
    one = time.perf_counter() - t
    # 64 scenes' chains together; with batch_steps < steps the per-step cost is extrapolated
    bp = PARAMS if batch_steps == PARAMS.steps else VisionParams(
        steps=batch_steps, burn_in=batch_steps // 5, thin=max(1, batch_steps // 80), anneal_steps=batch_steps // 10)
    t = time.perf_counter()
    infer_towers(obs, CAMS, bp, [np.random.default_rng(i) for i in range(64)])
    batch = (time.perf_counter() - t) / 64 * PARAMS.steps / batch_steps
    # naive: identical sampler and likelihood, TinyRenderer for every proposal (3 views at the working size)
    like = PybulletLikelihood(renderer, obs[:1], PARAMS)
    X0, n0 = np.zeros((1, PARAMS.max_blocks, 2)), np.array([4])
    t = time.perf_counter()
    run_chains(like, X0, n0, naive_steps, [np.random.default_rng(0)], PARAMS.prior(), Proposals(),
               burn_in=0, thin=1)
    naive_step = (time.perf_counter() - t) / naive_steps
    steps = PARAMS.steps
    two = two_worker_speedup(obs, max(100, batch_steps // 5))
    return {"steps": steps, "seconds_one_scene_one_chain": one, "batched_steps_run": batch_steps,
            "seconds_per_scene_batched_64": batch,
            "naive_pybullet_steps_run": naive_steps, "naive_seconds_per_step": naive_step,
            "naive_seconds_5000_steps_extrapolated": naive_step * steps,
            "speedup_one_chain": naive_step * steps / one, "speedup_batched": naive_step * steps / batch,
            **two, "projected_test_set_1000_scenes_2_cores_seconds": 1000 * batch / two["two_workers_speedup"]}


def _batch(obs, params):
    infer_towers(obs, CAMS, params, [np.random.default_rng(i) for i in range(len(obs))])


def two_worker_speedup(obs, steps):
    """Two processes, each a 64-scene batch (as two Ray tasks of the vision stage), against one alone:
    2 x t_alone / t_pair. On this machine's two vCPUs the vision scales far worse than the physics."""
    params = VisionParams(steps=steps, burn_in=steps // 5, thin=max(1, steps // 80), anneal_steps=steps // 10)
    ctx = mp.get_context("fork")

    def wall(k):
        procs = [ctx.Process(target=_batch, args=(obs, params)) for _ in range(k)]
        t = time.perf_counter()
        for q in procs:
            q.start()
        for q in procs:
            q.join()
        return time.perf_counter() - t

    alone, pair = [], []
    for _ in range(2):  # interleaved, the median of each
        alone.append(wall(1))
        pair.append(wall(2))
    a, b = float(np.median(alone)), float(np.median(pair))
    return {"two_workers_steps_run": steps, "two_workers_seconds_alone": a, "two_workers_seconds_pair": b,
            "two_workers_speedup": 2 * a / b}


def accuracy(renderer, n_scenes, seed=2016, params=None):
    params = params or PARAMS
    out = {"resolution": params.resolution, "pool": params.pool}
    for name, nb in (("test4", 4), ("transfer3", 3), ("transfer5", 5)):
        rng = np.random.default_rng([seed, nb])
        sd = 0.29 if nb == 4 else offset_sd_for(nb)
        towers = [sample_labelled_tower(rng, nb, sd, bool(i % 2)) for i in range(n_scenes)]
        errs, right, rates, t = [], 0, [], time.perf_counter()
        for a in range(0, n_scenes, 64):
            chunk = towers[a:a + 64]
            res = infer_towers(observe(renderer, chunk, params), CAMS, params,
                               [np.random.default_rng([seed, nb, a + i]) for i in range(len(chunk))])
            rates.append(res.acceptance_rates())
            for c, (bx, by) in enumerate(chunk):
                right += posterior_n(res, c) == nb
                m = posterior_mean(res, c, nb)
                if m is not None:
                    errs.extend(np.hypot(m[1:, 0] - bx[1:], m[1:, 1] - by[1:]).tolist())
        rates = np.concatenate(rates)
        out[name] = {"scenes": n_scenes, "n_blocks": nb, "offset_sd": sd, "n_blocks_right": right / n_scenes,
                     "median_error_m": float(np.median(errs)), "p90_error_m": float(np.percentile(errs, 90)),
                     "acceptance": {m: float(np.nanmean(rates[:, k])) for k, m in enumerate(MOVES)},
                     "seconds": time.perf_counter() - t}
        print(name, json.dumps(out[name]), flush=True)
    return out


def main():
    global PARAMS
    ap = argparse.ArgumentParser()
    ap.add_argument("--towers", type=int, default=200)
    ap.add_argument("--naive-steps", type=int, default=150)
    ap.add_argument("--batch-steps", type=int, default=PARAMS.steps,
                    help="steps of the 64-chain batched run (fewer: per-step cost extrapolated)")
    ap.add_argument("--accuracy", type=int, default=0, help="scenes per accuracy set (0: skip)")
    ap.add_argument("--steps", type=int, default=PARAMS.steps, help="MH steps (smoke runs only)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks/results/vision.json"))
    args = ap.parse_args()
    if args.steps != PARAMS.steps:
        PARAMS = VisionParams(steps=args.steps, burn_in=args.steps // 5, thin=max(1, args.steps // 80),
                              anneal_steps=args.steps // 10)
    res = {"load_average_at_start": os.getloadavg()[0], "cpus": os.cpu_count()}
    with TowerRenderer() as r:
        res["silhouette"] = [silhouette_agreement(r, args.towers, 64), silhouette_agreement(r, args.towers // 4, 128)]
        print(json.dumps(res["silhouette"]), flush=True)
        res["speed"] = speed(r, args.naive_steps, args.batch_steps)
        print(json.dumps(res["speed"]), flush=True)
        if args.accuracy:
            res["accuracy"] = accuracy(r, args.accuracy)
            res["accuracy_pooled_64"] = accuracy(r, args.accuracy, params=POOLED_64)
            res["accuracy_measured_at"] = time.strftime("%Y-%m-%d %H:%M:%S")
    res["load_average_at_end"] = os.getloadavg()[0]
    res["measured_at"] = time.strftime("%Y-%m-%d %H:%M:%S")
    from tasks.store import read_json, write_json
    if not args.accuracy and Path(args.out).exists():  # keep an earlier accuracy run, with its date
        old = read_json(Path(args.out))
        for key in ("accuracy", "accuracy_pooled_64", "accuracy_measured_at"):
            if key in old:
                res[key] = old[key]
    write_json(res, Path(args.out))
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
