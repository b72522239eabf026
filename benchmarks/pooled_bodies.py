"""Would re-posing a call's bodies, instead of making them anew for every run, keep the runs' numbers?

Making a body (pybullet's createMultiBody) costs a few hundred microseconds a block, re-posing one a
few; the script times both (placement_ms). ipe/physics.py
removes and recreates the tower's bodies for every run (_World.place). This script runs the same calls
(a fresh world, 20 runs) both ways: as ipe/physics.py does, and with the first run's bodies kept,
sent far apart for one collision pass between runs (so Bullet drops their contact manifolds, as removing
them does) and put back at the next run's start at rest. It prints how many runs end with bit-identical
block poses and how many fall alike, and the time a run of each. A lever that changes no number would
need no REVISION bump; one that does would need an agreement audit like bench_physics's.

    .venv/bin/python benchmarks/pooled_bodies.py [--towers 20] [--out benchmarks/results/pooled_bodies.json]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import pybullet as pb

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from conf.config import PhysicsConf  # noqa: E402
from ipe import physics as ph  # noqa: E402
from ipe.seeding import rng_for  # noqa: E402
from ipe.world import offset_sd_for, sample_tower  # noqa: E402
from tasks.store import write_json  # noqa: E402

SCALE = float(PhysicsConf().force_scale)  # the calibrated force scale, conf's default
SETTINGS = ((0.0, 0.0), (0.1, 0.0), (0.05, 40.0))  # (sigma, phi): unforced, noisy, calibrated force
RUNS_PER_CALL = 20


class PooledWorld(ph._World):
    """ipe/physics.py's world, but a call's bodies are made once and re-posed for each later run."""

    def reset(self, params):
        super().reset(params)
        self.pool: list[int] = []

    def place(self, xyz, params):
        if len(self.pool) != len(xyz):  # the call's first run (this script's towers all have 4 blocks)
            self.pool = list(super().place(xyz, params))
            return self.bodies
        c = self.client
        for i, b in enumerate(self.pool):  # far apart: the collision pass drops every pair's manifold
            pb.resetBasePositionAndOrientation(b, (1000.0 * (i + 1), 0.0, 50.0), (0, 0, 0, 1), physicsClientId=c)
        pb.performCollisionDetection(physicsClientId=c)
        for b, p in zip(self.pool, xyz):
            pb.resetBasePositionAndOrientation(b, p.tolist(), (0, 0, 0, 1), physicsClientId=c)
            pb.resetBaseVelocity(b, (0, 0, 0), (0, 0, 0), physicsClientId=c)
        return self.bodies


def placement_ms(p: ph.PhysicsParams, repeats: int = 200) -> dict:
    """ms to place a 4-block tower: removed and made anew (with its friction settings), or re-posed at rest."""
    world = ph._World()
    world.reset(p)
    start = ph.start_positions([0.0] * 4, [0.0] * 4, p.block_size)
    t = time.perf_counter()
    for _ in range(repeats):
        world.place(start, p)
    made = (time.perf_counter() - t) / repeats
    c, t = world.client, time.perf_counter()
    for _ in range(repeats):
        for b, q in zip(world.bodies, start):
            pb.resetBasePositionAndOrientation(b, q.tolist(), (0, 0, 0, 1), physicsClientId=c)
            pb.resetBaseVelocity(b, (0, 0, 0), (0, 0, 0), physicsClientId=c)
    reposed = (time.perf_counter() - t) / repeats
    pb.disconnect(c)
    return {"made_anew": 1e3 * made, "reposed": 1e3 * reposed}


def end_poses(world):
    return [pb.getBasePositionAndOrientation(b, physicsClientId=world.client) for b in world.bodies]


def compare(n_towers: int, p: ph.PhysicsParams) -> dict:
    made, pooled = ph._World(), PooledWorld()
    same_first = 0
    per_setting = {f"sigma={s:g} phi={f:g}": {"runs": 0, "bit_identical": 0, "same_fall": 0} for s, f in SETTINGS}
    t_made = t_pooled = 0.0
    rng = rng_for("pooled_bodies")
    for i in range(n_towers):
        bx, by = sample_tower(rng, 4, offset_sd_for(4))
        for sigma, phi in SETTINGS:
            made.reset(p)
            pooled.reset(p)
            row = per_setting[f"sigma={sigma:g} phi={phi:g}"]
            for r in range(RUNS_PER_CALL):
                noise, angles = ph._run_draws(rng_for("pooled_bodies", i, r, sigma, phi), 4, sigma, p)
                start = ph.start_positions(bx + noise[:, 0], by + noise[:, 1], p.block_size)
                force = p.force_newtons(phi, 4)
                t0 = time.perf_counter()
                a = ph.run_once(made, start, angles, force, p)
                t1 = time.perf_counter()
                b = ph.run_once(pooled, start, angles, force, p)
                t_pooled += time.perf_counter() - t1
                t_made += t1 - t0
                bits = end_poses(made) == end_poses(pooled)
                row["runs"] += 1
                row["bit_identical"] += bits
                row["same_fall"] += a[0] == b[0]
                same_first += bits and r == 0
    for w in (made, pooled):
        pb.disconnect(w.client)
    n = sum(row["runs"] for row in per_setting.values())
    return {"runs": n, "calls": n // RUNS_PER_CALL,
            "bit_identical_end_poses": sum(row["bit_identical"] for row in per_setting.values()),
            "bit_identical_first_runs_of_a_call": same_first,
            "same_fall": sum(row["same_fall"] for row in per_setting.values()),
            "ms_per_run_recreated": 1e3 * t_made / n, "ms_per_run_pooled": 1e3 * t_pooled / n,
            "maximal_coordinates": p.maximal_coordinates, "force_scale": p.force_scale,
            "per_setting": per_setting}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--towers", type=int, default=20)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "pooled_bodies.json")
    args = ap.parse_args(argv)
    p = ph.PhysicsParams(force_scale=SCALE)
    out = {**compare(args.towers, p), "placement_ms_4_blocks": placement_ms(p)}
    print(f"{out['runs']} runs in {out['calls']} calls: bit-identical end poses {out['bit_identical_end_poses']} "
          f"({out['bit_identical_first_runs_of_a_call']} of them a call's first run), same fall {out['same_fall']}; "
          f"ms a run: recreated {out['ms_per_run_recreated']:.2f}, pooled {out['ms_per_run_pooled']:.2f}")
    print(f"placing 4 blocks: made anew {out['placement_ms_4_blocks']['made_anew']:.3f} ms, "
          f"re-posed {out['placement_ms_4_blocks']['reposed']:.3f} ms")
    for label, row in out["per_setting"].items():
        print(f"  {label}: bit-identical {row['bit_identical']}/{row['runs']}, same fall {row['same_fall']}")
    write_json(out, args.out)
    return out


if __name__ == "__main__":
    main()
