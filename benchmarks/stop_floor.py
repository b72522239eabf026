"""How fast could a simulation get? The early stop's floor, and towers packed in one world.

Issue 3 asks 4x against the naive run (pybullet's default multibodies, a fresh world, all 200 steps) with
the same fall in 99.5% of runs, and names the levers: maximal coordinates, shapes kept, and stopping a run
early once the force period is over and the tower is at rest or its top block has dropped. Bullet's own
stepping is what is left when every other cost is gone, so this script measures that floor:

1. Each of bench_physics.py's runs (its towers, noise and force directions), in both coordinate models,
   goes all 200 steps from a fresh world, with only its `stepSimulation` calls timed. At every early-stop
   check it asks two rules whether the run could stop there: ipe/physics.py's own (its `_check`, with
   `run_once`'s count of quiet checks), and the issue's loosest reading, "fall only": stop as soon as no
   force that can slide the bottom block acts and the top block has dropped by twice the fall threshold
   (or the stack is at rest and stands, as ipe/physics.py). Each rule's stop gives the run's outcome there
   and what stepping alone cost up to it: a simulation's floor under that rule, with no body making, no
   checks and no world reset. ipe/physics.py's `run_once` is run too, from a fresh world: its outcome must
   be the one its rule gave here (the script stops if not), which checks that this loop is its loop.
2. The naive run, timed as bench_physics.py times it, in the same run: the ratios are against it.
3. Towers packed in one world (50 m apart, all 200 steps, unforced): the stepping cost per tower and
   step of 5 and of 20 towers in one world, against the same towers each alone, to see whether a
   step's fixed cost is worth sharing.

    .venv/bin/python benchmarks/stop_floor.py [--towers 300] [--out benchmarks/results/stop_floor.json]
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np
import pybullet as pb

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from ipe import physics as ph  # noqa: E402
from ipe.seeding import rng_for  # noqa: E402
from ipe.world import offset_sd_for, sample_tower  # noqa: E402
from tasks.store import write_json  # noqa: E402
from bench_physics import SIGMAS, default_scale, naive_once  # noqa: E402

RULES = ("shipped", "fall_only")
PACKED = (5, 20)  # towers in one world, each against the same towers alone
SPACING = 50.0  # m between packed towers: far more than a 4-block tower's blocks scatter in 2 s


def floor_run(world: ph._World, start, angles, force, p: ph.PhysicsParams) -> dict:
    """All steps from a fresh world; per rule, the step it would stop at, the outcome there and the
    stepping time up to it; and the full run's outcome."""
    world.reset(p)
    c = world.client
    bodies = world.place(start, p)
    top_z0 = start[-1, 2]
    holding = p.holding_force()
    check_every = max(1, int(round(ph.CHECK_SECONDS / p.dt)))
    stop = {}
    quiet_run = 0
    stepping = 0.0
    for k in range(p.n_steps):
        if k < p.n_force_steps and force > 0:
            ph.push(c, bodies[0], k, angles, force, p)
        t = time.perf_counter()
        pb.stepSimulation(physicsClientId=c)
        stepping += time.perf_counter() - t
        done = k + 1
        if done % check_every or done >= p.n_steps or len(stop) == len(RULES):
            continue
        pushed = done < p.n_force_steps and force > holding
        if "shipped" not in stop:  # run_once's own test, as it makes it
            decided, quiet = ph._check(c, bodies, start, top_z0, p, pushed)
            quiet_run = quiet_run + 1 if quiet else 0
            if decided or quiet_run >= ph.REST_CHECKS:
                stop["shipped"] = (done, stepping, ph.outcome(c, bodies, start, p))
        if "fall_only" not in stop and not pushed:
            z = pb.getBasePositionAndOrientation(bodies[-1], physicsClientId=c)[0][2]
            if top_z0 - z > 2 * p.fall_threshold:
                stop["fall_only"] = (done, stepping, ph.outcome(c, bodies, start, p))
    end = ph.outcome(c, bodies, start, p)
    for rule in RULES:
        if rule not in stop:
            stop[rule] = (p.n_steps, stepping, end)
    # "fall only" also stops where the shipped rule does before the top block drops (a standing stack)
    if stop["shipped"][0] < stop["fall_only"][0]:
        stop["fall_only"] = stop["shipped"]
    return {"stop": stop, "end": end, "stepping_full": stepping}


def _stepping_us(towers, p: ph.PhysicsParams) -> float:
    """Stepping time a tower and step, these towers together in one fresh world, all 200 steps, unforced."""
    world = ph._World()
    world.reset(p)
    c = world.client
    grid = [(SPACING * (j % 5), SPACING * (j // 5), 0.0) for j in range(len(towers))]
    world.place(np.concatenate([ph.start_positions(bx, by, p.block_size) + at
                                for (bx, by), at in zip(towers, grid)]), p)  # ipe/physics.py's own bodies
    t = time.perf_counter()
    for _ in range(p.n_steps):
        pb.stepSimulation(physicsClientId=c)
    us = 1e6 * (time.perf_counter() - t) / (p.n_steps * len(towers))
    pb.disconnect(c)
    return us


def packed(towers, p: ph.PhysicsParams, n: int) -> dict:
    """The same n towers, each in its own world, then all n in one: stepping us a tower and step."""
    groups = [towers[g:g + n] for g in range(0, (len(towers) // n) * n, n)][:max(1, 20 // n)]
    alone = float(np.mean([_stepping_us([t], p) for g in groups for t in g]))
    together = float(np.mean([_stepping_us(g, p) for g in groups]))
    return {"alone_us": alone, "packed_us": together, "packed_over_alone": together / alone}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--towers", type=int, default=300)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "stop_floor.json"))
    a = ap.parse_args(argv)
    if a.towers < 20:
        ap.error("--towers: must be >= 20")
    scale = default_scale()
    base = ph.PhysicsParams()
    models = {"multibody": dataclasses.replace(base, maximal_coordinates=False),
              "maximal": dataclasses.replace(base, maximal_coordinates=True)}
    rng = rng_for("bench_physics", "towers")
    towers = [sample_tower(rng, 4, offset_sd_for(4)) for _ in range(a.towers)]
    settings = [(f"sigma={s} phi=0", s, 0.0) for s in SIGMAS]
    settings += [(f"sigma={s} phi=40 literal", s, 40.0) for s in SIGMAS]
    settings += [(f"sigma={s} phi=40 calibrated", s, 40.0 * scale) for s in SIGMAS]
    naive_world, floor_world, fast_world = ph._World(), ph._World(), ph._World()
    out = {"towers": a.towers, "force_scale": scale, "settings": {}}
    t_start = time.perf_counter()
    print(f"{a.towers} towers x {len(settings)} settings x {len(models)} models, every run all 200 steps:", flush=True)
    for label, sigma, newtons in settings:
        row = {"naive_ms": 0.0}
        acc = {m: {"stepping_full_ms": 0.0, **{f"{r}_{k}": 0.0 for r in RULES
                                              for k in ("steps", "floor_ms", "same_fall", "same_graded")}}
               for m in models}
        for i, (bx, by) in enumerate(towers):
            rng2 = rng_for("bench_physics", i, 0, sigma, newtons)  # bench_physics's own draws
            noise, angles = ph._run_draws(rng2, len(bx), sigma, base)
            start = ph.start_positions(bx + noise[:, 0], by + noise[:, 1], base.block_size)
            t = time.perf_counter()
            naive_once(start, angles, newtons, base, naive_world)
            row["naive_ms"] += 1e3 * (time.perf_counter() - t)
            for m, p in models.items():
                run = floor_run(floor_world, start, angles, newtons, p)
                fast_world.reset(p)
                shipped = ph.run_once(fast_world, start, angles, newtons, p)
                if shipped != run["stop"]["shipped"][2]:
                    sys.exit(f"{label}, tower {i}, {m}: run_once gave {shipped}, this script's copy of its "
                             f"stop {run['stop']['shipped'][2]}: the loop here is not run_once's")
                acc[m]["stepping_full_ms"] += 1e3 * run["stepping_full"]
                for rule, (steps, stepping, (fell, moved)) in run["stop"].items():
                    acc[m][f"{rule}_steps"] += steps
                    acc[m][f"{rule}_floor_ms"] += 1e3 * stepping
                    acc[m][f"{rule}_same_fall"] += fell == run["end"][0]
                    acc[m][f"{rule}_same_graded"] += moved == run["end"][1]
        n = len(towers)
        row["naive_ms"] /= n
        for m in models:
            row[m] = {k: v / n for k, v in acc[m].items()}
            for rule in RULES:
                row[m][f"{rule}_ceiling_vs_naive"] = row["naive_ms"] / row[m][f"{rule}_floor_ms"]
        out["settings"][label] = row
        print(f"  {label:28s} naive {row['naive_ms']:5.2f} ms | " + " | ".join(
            f"{m}: all steps {row[m]['stepping_full_ms']:5.2f} ms; " + ", ".join(
                f"{rule} {row[m][f'{rule}_steps']:5.1f} steps {row[m][f'{rule}_floor_ms']:4.2f} ms "
                f"(x{row[m][f'{rule}_ceiling_vs_naive']:.2f}, fall {row[m][f'{rule}_same_fall']:.3f}, "
                f"graded {row[m][f'{rule}_same_graded']:.3f})" for rule in RULES) for m in models), flush=True)

    def mean(*keys):
        return float(np.mean([_get(v, keys) for v in out["settings"].values()]))

    naive = mean("naive_ms")
    out["summary"] = {"naive_ms": naive, **{
        m: {**{f"{rule}_floor_ms": mean(m, f"{rule}_floor_ms") for rule in RULES},
            **{f"{rule}_ceiling_vs_naive": naive / mean(m, f"{rule}_floor_ms") for rule in RULES},
            **{f"{rule}_steps": mean(m, f"{rule}_steps") for rule in RULES},
            **{f"{rule}_same_graded": mean(m, f"{rule}_same_graded") for rule in RULES},
            "stepping_full_ms": mean(m, "stepping_full_ms")} for m in models}}
    out["packed"] = {m: {str(k): packed(towers, p, k) for k in PACKED} for m, p in models.items()}
    out["wall_s"] = time.perf_counter() - t_start
    s = out["summary"]
    print(f"Mean over settings: naive {naive:.2f} ms a simulation.")
    for m in models:
        print(f"  {m}: stepping alone, all 200 steps {s[m]['stepping_full_ms']:.2f} ms; " + "; ".join(
            f"to the {rule} stop {s[m][f'{rule}_floor_ms']:.2f} ms ({s[m][f'{rule}_steps']:.1f} steps), "
            f"at most x{s[m][f'{rule}_ceiling_vs_naive']:.2f} against naive" for rule in RULES))
    for m, per in out["packed"].items():
        print(f"  {m}, towers packed in one world against the same towers alone: " + ", ".join(
            f"{k} together {v['packed_us']:.1f} us a tower-step against {v['alone_us']:.1f} (x{v['packed_over_alone']:.2f})"
            for k, v in per.items()))
    write_json(out, Path(a.out))
    print(f"wrote {a.out} ({out['wall_s']:.0f} s)")


def _get(d, keys):
    for k in keys:
        d = d[k]
    return d


if __name__ == "__main__":
    main()
