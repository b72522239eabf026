"""IPE physics: the fast simulation (ipe/physics.py) against the naive one, and 1 vs 2 Ray workers.

Naive: resetSimulation and recreate everything (ground, shapes, bodies) for every simulation, default
(reduced) coordinates, always the full 200 steps. Fast: ipe/physics.py (maximal coordinates, a fresh
world every 20 runs as simulate_falls makes one per call, bodies removed and recreated in it, early
stop); fast_reduced: the same with pybullet's default multibodies. All see the same towers, noise and
force directions, so their fall outcomes are compared run by run: the fall outcome against the naive run,
and against a fresh-world full run with maximal coordinates both the fall and the graded response (the
fraction of blocks moved), which isolates what the world reuse and the early stop change. The noise floor:
the naive run against itself started 1 um to the side, what any method that does not repeat the naive
run's arithmetic exactly can hope for (if it is far above the fast run's agreement, the disagreement is
the model, not chaos).

    .venv/bin/python benchmarks/bench_physics.py [--towers 500] [--force-scale S] [--out benchmarks/results/physics.json]

--force-scale defaults to the fitted one in DATA_ROOT/calibration/force_scale.json if present, else the
config's default (461, fitted to Table 1); phi = 40 is run both literally (40 N) and at that scale.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import multiprocessing
import os
import sys
import time
from pathlib import Path

import numpy as np
import pybullet as pb
import ray

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from ipe import physics as ph  # noqa: E402
from ipe.seeding import rng_for  # noqa: E402
from ipe.world import is_stable, offset_sd_for, sample_tower  # noqa: E402
from tasks.store import write_json  # noqa: E402

SIGMAS = (0.0, 0.1)
PAPER_SIMS = 1000 * 25 * 20  # the paper's grid: 1,000 scenes x 25 cells x 20 runs
RUNS_PER_CALL = 20  # simulate_falls resets its world once per call: a scene's 20 runs in one cell
SHIFT = 1e-6  # m, every block's start moved along x for the noise floor (the size of the world-history drift, see ipe/physics.py _World)


def naive_once(start: np.ndarray, angles: np.ndarray, force: float, p: ph.PhysicsParams, world: ph._World,
               maximal: bool = False, engine: dict | None = None, before_step=None) -> tuple[bool, float]:
    """Everything made anew for this one run (resetSimulation, ground, shapes, bodies), all 200 steps.
    engine: Bullet parameters set after the reset; before_step(client, bodies): called before each step
    (both for benchmarks/coordinate_models.py)."""
    q = dataclasses.replace(p, maximal_coordinates=maximal)
    world.reset(q)
    if engine:
        pb.setPhysicsEngineParameter(physicsClientId=world.client, **engine)
    bodies, c = world.place(start, q), world.client
    for k in range(p.n_steps):
        if k < p.n_force_steps and force > 0:
            ph.push(c, bodies[0], k, angles, force, p)  # the same perturbation and outcome rule as the fast run
        if before_step:
            before_step(c, bodies)
        pb.stepSimulation(physicsClientId=c)
    return ph.outcome(c, bodies, start, p)


def compare(towers, settings, p: ph.PhysicsParams):
    """Interleaved per simulation (same draws for every method) and across settings (each tower in every
    setting before the next tower), so the host's drift in speed hits every method and setting alike.

    naive: pybullet's defaults (multibodies), a fresh world and all 200 steps. fast: ipe/physics.py as
    configured (maximal coordinates). fast_reduced: ipe/physics.py with pybullet's default multibodies.
    naive_maximal: a fresh world and all 200 steps with maximal coordinates, which isolates what the
    world reuse and the early stop change (nothing, if they are right), and, timed, what they buy within
    one physical model (the rest of fast's speedup is the coordinates'). The fast runs reset their world
    every RUNS_PER_CALL simulations, inside their timing, as simulate_falls does once per call."""
    naive_world, world, world_reduced = ph._World(), ph._world(), ph._World()
    reduced = dataclasses.replace(p, maximal_coordinates=False)
    t = {label: dict.fromkeys(("naive", "fast", "fast_reduced", "naive_maximal"), 0.0) for label, _, _ in settings}
    same = {label: dict.fromkeys(("fast", "fast_reduced", "fast_vs_naive_maximal", "graded_fast_vs_naive_maximal",
                                  "naive_shifted"), 0) for label, _, _ in settings}
    rule = {label: dict.fromkeys(("naive", "fast"), 0) for label, _, _ in settings}
    resets = []
    for i, (bx, by) in enumerate(towers):
        # every setting pays one reset per RUNS_PER_CALL of its runs (counting runs across settings put
        # every reset in a sigma = 0 setting: 6 settings divide 20 runs unevenly)
        fresh = i % RUNS_PER_CALL == 0
        for label, sigma, newtons in settings:
            rng = rng_for("bench_physics", i, 0, sigma, newtons)
            noise, angles = ph._run_draws(rng, len(bx), sigma, p)
            start = ph.start_positions(bx + noise[:, 0], by + noise[:, 1], p.block_size)
            t0 = time.perf_counter()
            a, _ = naive_once(start, angles, newtons, p, naive_world)
            t1 = time.perf_counter()
            if fresh:
                world.reset(p)
                resets.append(time.perf_counter() - t1)
            b, b_moved = ph.run_once(world, start, angles, newtons, p)
            t2 = time.perf_counter()
            if fresh:
                world_reduced.reset(reduced)
            r, _ = ph.run_once(world_reduced, start, angles, newtons, reduced)
            t3 = time.perf_counter()
            for k, dt in (("naive", t1 - t0), ("fast", t2 - t1), ("fast_reduced", t3 - t2)):
                t[label][k] += dt
            t4 = time.perf_counter()
            full, full_moved = naive_once(start, angles, newtons, p, naive_world, maximal=True)
            t[label]["naive_maximal"] += time.perf_counter() - t4
            shifted, _ = naive_once(start + (SHIFT, 0.0, 0.0), angles, newtons, p, naive_world)
            sm = same[label]
            sm["fast"] += a == b
            sm["fast_reduced"] += a == r
            sm["fast_vs_naive_maximal"] += b == full
            # the graded response: what the early stop can change (a block at rest hit later by a falling one)
            sm["graded_fast_vs_naive_maximal"] += b_moved == full_moved
            sm["naive_shifted"] += a == shifted
            if newtons == 0:  # unforced: who agrees with the centre-of-mass rule
                unstable = not is_stable(start[:, 0], start[:, 1])
                rule[label]["naive"] += a == unstable
                rule[label]["fast"] += b == unstable
    n, out = len(towers), {}
    for label, sigma, newtons in settings:
        tl, sm = t[label], same[label]
        row = {"sigma": sigma, "force_newtons": newtons, **{f"{k}_ms": 1e3 * v / n for k, v in tl.items()},
               "speedup": tl["naive"] / tl["fast"], "speedup_reduced": tl["naive"] / tl["fast_reduced"],
               "speedup_vs_naive_maximal": tl["naive_maximal"] / tl["fast"],
               **{f"agreement_{k}": v / n for k, v in sm.items()}}
        if newtons == 0:
            row.update(rule_agreement_naive=rule[label]["naive"] / n, rule_agreement_fast=rule[label]["fast"] / n)
        out[label] = row
        print(f"  {label:30s} naive {row['naive_ms']:6.2f} ms | fast {row['fast_ms']:6.2f} ms x{row['speedup']:.2f}, "
              f"same {sm['fast']}/{n} (vs naive with maximal coordinates {sm['fast_vs_naive_maximal']}/{n}) | "
              f"fast_reduced {row['fast_reduced_ms']:6.2f} ms x{row['speedup_reduced']:.2f}, same {sm['fast_reduced']}/{n} | "
              f"moved fraction as the full run {sm['graded_fast_vs_naive_maximal']}/{n} | "
              f"naive vs naive shifted {SHIFT:g} m {sm['naive_shifted']}/{n}",
              flush=True)
    for w in (naive_world, world_reduced):
        pb.disconnect(w.client)
    return out, 1e3 * float(np.mean(resets))


def _chunk(towers, sigma, newtons, p, offset, runs=4):
    t = time.perf_counter()
    for i, tower in enumerate(towers):
        ph.simulate_falls([tower], sigma, newtons, runs, ("bench_physics_ray", offset + i), p)
    return time.perf_counter() - t


def _split(towers, n_chunks):
    """[(chunk of towers, offset of its first)]: the same chunks for Ray and for plain processes."""
    size = math.ceil(len(towers) / n_chunks)
    return [(towers[a:a + size], a) for a in range(0, len(towers), size)]


def ray_scaling(towers, sigma, newtons, p, n_chunks=32, repeats=5):
    """Same chunks (4 runs per tower) as 1-CPU Ray tasks on one Ray instance of 2 CPUs, at most one, then
    two, in flight (the same two warm worker processes serve both). The two alternate `repeats` times;
    this host's speed swings by tens of percent within a minute, so the figure is the median of the
    ratios of adjacent pairs, beside the ratio of the best runs. (Before, 2-CPU tasks made the one-worker
    runs: Ray then started a fresh worker process at every switch of task shape, new PIDs each time, and
    that start-up was counted against two workers.) 32 chunks of ~0.3 s: the sweep streams a thousand
    tasks a grid, so what matters is the steady state, not the last round's idle tail. Waiting for a
    task before sending the next costs the one-worker runs a few ms a task (20 tasks of 60 ms took
    1.28 s), about 1% of a 0.3 s chunk, which favours two workers by that much."""
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    chunks = _split(towers, n_chunks)
    task = ray.remote(num_cpus=1)(_chunk)

    def run(window):
        pending = []
        for ch, a in chunks:
            if len(pending) >= window:
                _, pending = ray.wait(pending, num_returns=1)
            pending.append(task.remote(ch, sigma, newtons, p, a))
        ray.get(pending)

    ray.get([task.remote(towers[:40], sigma, newtons, p, 0) for _ in range(2)])  # start and warm both
    walls = {1: [], 2: []}
    for _ in range(repeats):
        for workers in walls:
            t = time.perf_counter()
            run(workers)
            walls[workers].append(time.perf_counter() - t)
            print(f"  {workers} worker(s): {walls[workers][-1]:.2f} s for {len(towers)} x 4 simulations", flush=True)
    ray.shutdown()
    return walls


def scaling(walls) -> dict:
    pairs = [a / b for a, b in zip(walls[1], walls[2])]
    return {"median_pair_ratio": float(np.median(pairs)), "best_ratio": min(walls[1]) / min(walls[2]),
            "pair_ratios": pairs, "walls_s": {str(k): v for k, v in walls.items()}}


def _chunks_task(args):
    return sum(_chunk(*a) for a in args)


def process_scaling(towers, sigma, newtons, p, n_chunks=32, repeats=5):
    """The machine's own ceiling for two workers: the same chunks in one, then two, plain processes (no
    Ray), warmed and alternated like ray_scaling. Two busy cores of this VM are each slower than one."""
    chunks = [(ch, sigma, newtons, p, a) for ch, a in _split(towers, n_chunks)]
    walls = {1: [], 2: []}
    with multiprocessing.get_context("spawn").Pool(2) as pool:
        pool.map(_chunks_task, [[(towers[:40], sigma, newtons, p, 0)]] * 2, chunksize=1)  # warm both
        for _ in range(repeats):
            t = time.perf_counter()
            pool.apply(_chunks_task, (chunks,))
            walls[1].append(time.perf_counter() - t)
            t = time.perf_counter()
            pool.map(_chunks_task, [[c] for c in chunks], chunksize=1)
            walls[2].append(time.perf_counter() - t)
            print(f"  plain processes: 1 {walls[1][-1]:.2f} s, 2 {walls[2][-1]:.2f} s", flush=True)
    return walls


def default_scale() -> float:
    """The fitted scale in DATA_ROOT/calibration/force_scale.json if flows/calibrate.py wrote one, else the
    config's default (itself fitted, docs/calibration.md)."""
    path = Path(os.environ.get("DATA_ROOT", ROOT / "data")) / "calibration" / "force_scale.json"
    if path.exists():
        return float(json.loads(path.read_text())["force_scale"])
    from conf.config import PhysicsConf
    return float(PhysicsConf().force_scale)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--towers", type=int, default=500, help="random 4-block towers (>= 10)")
    ap.add_argument("--force-scale", type=float, default=None, help="N per unit phi for the calibrated settings")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "physics.json"))
    a = ap.parse_args(argv)
    if a.towers < 10:
        ap.error("--towers: must be >= 10")
    scale = a.force_scale if a.force_scale is not None else default_scale()
    if not scale > 0:
        ap.error("--force-scale: must be > 0")
    p = ph.PhysicsParams()
    rng = rng_for("bench_physics", "towers")
    towers = [sample_tower(rng, 4, offset_sd_for(4)) for _ in range(a.towers)]
    settings = [(f"sigma={s} phi=0", s, 0.0) for s in SIGMAS]
    settings += [(f"sigma={s} phi=40 literal (40 N)", s, 40.0) for s in SIGMAS]
    settings += [(f"sigma={s} phi=40 x {scale:g} N", s, 40.0 * scale) for s in SIGMAS]
    print(f"{a.towers} towers x {len(settings)} settings, naive vs fast, one core:", flush=True)
    per, reset_ms = compare(towers, settings, p)
    n_total = a.towers * len(settings)

    def mean(key):
        return sum(v[key] for v in per.values()) / len(per)

    naive_ms, fast_ms, reduced_ms = mean("naive_ms"), mean("fast_ms"), mean("fast_reduced_ms")
    naive_maximal_ms = mean("naive_maximal_ms")
    print("Ray scaling (fast simulation, calibrated force, sigma=0.1):", flush=True)
    walls = ray_scaling(towers, 0.1, 40.0 * scale, p)
    ray_fig = scaling(walls)
    ratio = ray_fig["median_pair_ratio"]
    print("The same without Ray (plain processes):", flush=True)
    plain = scaling(process_scaling(towers, 0.1, 40.0 * scale, p))
    # The paper's grid: one phi=0 column, four forced columns (~phi 40 x scale), mean over both sigmas.
    def grid_ms(key):
        return (np.mean([per[f"sigma={s} phi=0"][key] for s in SIGMAS])
                + 4 * np.mean([per[f"sigma={s} phi=40 x {scale:g} N"][key] for s in SIGMAS])) / 5

    forced = [v for v in per.values() if v["force_newtons"] > p.holding_force()]
    weak = [v for v in per.values() if v["force_newtons"] <= p.holding_force()]
    result = {
        "towers": a.towers, "simulations_per_method": n_total, "force_scale": scale,
        "naive_ms_per_sim": naive_ms, "fast_ms_per_sim": fast_ms, "speedup": naive_ms / fast_ms,
        # a fresh world per simulate_falls call (ipe/physics.py _World): its cost, part of fast_ms
        "world_reset_ms": reset_ms, "world_reset_share_of_a_call": reset_ms / (RUNS_PER_CALL * fast_ms),
        "outcome_agreement": mean("agreement_fast"),
        "outcome_agreement_unforced_or_weak_force": float(np.mean([v["agreement_fast"] for v in weak])),
        "outcome_agreement_calibrated_force": float(np.mean([v["agreement_fast"] for v in forced])),
        "noise_floor_naive_vs_naive_shifted": mean("agreement_naive_shifted"),
        "noise_floor_calibrated_force": float(np.mean([v["agreement_naive_shifted"] for v in forced])),
        # the levers other than the coordinates, within one physical model: fast against the naive run
        # with maximal coordinates (fast_reduced against naive is the same within multibodies)
        "naive_maximal_ms_per_sim": naive_maximal_ms, "speedup_vs_naive_maximal": naive_maximal_ms / fast_ms,
        "outcome_agreement_vs_naive_with_maximal_coordinates": mean("agreement_fast_vs_naive_maximal"),
        "graded_response_agreement_vs_naive_with_maximal_coordinates": mean("agreement_graded_fast_vs_naive_maximal"),
        "fast_reduced_ms_per_sim": reduced_ms, "speedup_reduced": naive_ms / reduced_ms,
        "outcome_agreement_reduced": mean("agreement_fast_reduced"),
        "per_setting": per,
        "ray_2_vs_1_speedup": ratio, "ray_scaling": ray_fig, "plain_processes_scaling": plain,
        "paper_grid_simulations": PAPER_SIMS, "paper_grid_fast_ms_per_sim_one_core": grid_ms("fast_ms"),
        "paper_grid_projected_s_on_2_cores": PAPER_SIMS * grid_ms("fast_ms") / 1e3 / ratio,
        "paper_grid_projected_s_on_2_cores_reduced": PAPER_SIMS * grid_ms("fast_reduced_ms") / 1e3 / ratio,
        "notes": "ms are means over settings (each setting equally weighted); the projection weights one phi=0 "
                 "and four calibrated-force columns and divides by the measured 2-worker speedup.",
    }
    print(f"naive {naive_ms:.2f} ms/sim, fast {fast_ms:.2f} ms/sim: x{naive_ms / fast_ms:.2f}; same outcome "
          f"{100 * result['outcome_agreement']:.2f}% (unforced/weak {100 * result['outcome_agreement_unforced_or_weak_force']:.2f}%, "
          f"calibrated force {100 * result['outcome_agreement_calibrated_force']:.2f}%; vs naive with maximal "
          f"coordinates {100 * result['outcome_agreement_vs_naive_with_maximal_coordinates']:.2f}% at "
          f"x{result['speedup_vs_naive_maximal']:.2f}, noise floor "
          f"{100 * result['noise_floor_naive_vs_naive_shifted']:.2f}%, calibrated {100 * result['noise_floor_calibrated_force']:.2f}%; moved fraction "
          f"{100 * result['graded_response_agreement_vs_naive_with_maximal_coordinates']:.2f}%); "
          f"fast_reduced x{naive_ms / reduced_ms:.2f}, same {100 * result['outcome_agreement_reduced']:.2f}%; "
          f"2 workers x{ratio:.2f} (median of pairs; best runs x{ray_fig['best_ratio']:.2f}; plain processes "
          f"x{plain['median_pair_ratio']:.2f}); paper grid on 2 cores ~{result['paper_grid_projected_s_on_2_cores'] / 60:.1f} min "
          f"(reduced {result['paper_grid_projected_s_on_2_cores_reduced'] / 60:.1f} min)", flush=True)
    write_json(result, Path(a.out))


if __name__ == "__main__":
    main()
