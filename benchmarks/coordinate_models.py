"""Can a Bullet setting make maximal coordinates fall as pybullet's default multibodies do?

bench_physics.py finds the two coordinate models agree run for run unforced and under weak forces but
not under the calibrated force (94%), which is what keeps maximal coordinates, 1.6x cheaper a step,
from counting as a lever at 99.5%. This script runs the same towers, noise and force directions with
multibodies at pybullet's defaults (the reference) and with maximal coordinates under each setting
below, all 200 steps from a fresh world, and prints the share of runs whose fall agrees with the
reference. A setting that changes the multibodies too is printed with their agreement, so a setting that
only moves both is not mistaken for one that brings them together.

    .venv/bin/python benchmarks/coordinate_models.py [--towers 150] [--out benchmarks/results/coordinate_models.json]
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import pybullet as pb

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from conf.config import PhysicsConf  # noqa: E402
from ipe import physics as ph  # noqa: E402
from ipe.seeding import rng_for  # noqa: E402
from ipe.world import offset_sd_for, sample_tower  # noqa: E402
from tasks.store import write_json  # noqa: E402
from bench_physics import naive_once  # noqa: E402  (its naive run: fresh world, all 200 steps)

SCALE = float(PhysicsConf().force_scale)  # the calibrated force scale, conf's default
SETTINGS = {"pybullet defaults": {}, "pyramid friction": dict(enableConeFriction=0),
            "no split impulse": dict(useSplitImpulse=0), "warm start 0": dict(warmStartingFactor=0.0),
            "restitution threshold 0": dict(restitutionVelocityThreshold=0.0)}
SETTINGS.update({f"erp {e}": dict(erp=e) for e in (0.05, 0.8)})
SETTINGS.update({f"contactERP {e}": dict(contactERP=e) for e in (0.05, 0.1, 0.4)})
SETTINGS.update({f"frictionERP {e}": dict(frictionERP=e) for e in (0.05, 0.8)})
MULTIBODY_DAMPING = 0.04  # btMultiBody's default linear and angular damping (btRigidBody's is 0)


def _damp_as_multibody(c: int, bodies, mass: float, inertia: float):
    """btMultiBody's damping, -m v (d + d |v|) and -I w (d + d |w|), applied to rigid bodies as forces."""
    d = MULTIBODY_DAMPING
    for b in bodies:
        v, w = pb.getBaseVelocity(b, physicsClientId=c)
        pos, _ = pb.getBasePositionAndOrientation(b, physicsClientId=c)
        kl, ka = mass * d * (1 + math.hypot(*v)), inertia * d * (1 + math.hypot(*w))
        pb.applyExternalForce(b, -1, [-kl * x for x in v], pos, pb.WORLD_FRAME, physicsClientId=c)
        pb.applyExternalTorque(b, -1, [-ka * x for x in w], pb.WORLD_FRAME, physicsClientId=c)


def full_run(world, start, angles, force, p, maximal: bool, engine: dict, damp: bool = False) -> bool:
    mass = p.density * p.block_size ** 3
    damping = (lambda c, bodies: _damp_as_multibody(c, bodies, mass, mass * p.block_size ** 2 / 6)) if damp else None
    return naive_once(start, angles, force, p, world, maximal, engine, damping)[0]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--towers", type=int, default=150)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "coordinate_models.json"))
    a = ap.parse_args(argv)
    p, world = ph.PhysicsParams(), ph._World()
    rng = rng_for("bench_physics", "towers")  # bench_physics.py's towers and draws
    towers = [sample_tower(rng, 4, offset_sd_for(4)) for _ in range(a.towers)]
    runs = []
    for sigma, newtons in ((0.0, 40 * SCALE), (0.1, 40 * SCALE)):
        for i, (bx, by) in enumerate(towers):
            noise, angles = ph._run_draws(rng_for("bench_physics", i, 0, sigma, newtons), len(bx), sigma, p)
            start = ph.start_positions(bx + noise[:, 0], by + noise[:, 1], p.block_size)
            runs.append((start, angles, newtons, full_run(world, start, angles, newtons, p, False, {})))
    print(f"{len(runs)} runs at phi = 40 x {SCALE:g} N (sigma 0 and 0.1); fall agreement with multibodies at "
          f"pybullet's defaults:")
    out = {"runs": len(runs), "force_newtons": 40 * SCALE, "sigmas": [0.0, 0.1], "agreement": {}}
    for name, engine in SETTINGS.items():
        mx = sum(full_run(world, s, an, f, p, True, engine) == ref for s, an, f, ref in runs) / len(runs)
        mb = sum(full_run(world, s, an, f, p, False, engine) == ref for s, an, f, ref in runs) / len(runs)
        out["agreement"][name] = {"engine": engine, "maximal": mx, "multibodies": mb}
        print(f"  {name:26s} maximal {100 * mx:5.1f}%   multibodies under the same setting {100 * mb:5.1f}%",
              flush=True)
    mx = sum(full_run(world, s, an, f, p, True, {}, damp=True) == ref for s, an, f, ref in runs) / len(runs)
    out["agreement"]["multibody damping on rigid bodies"] = {"maximal": mx}
    print(f"  {'multibody damping on rigid':26s} maximal {100 * mx:5.1f}%")
    write_json(out, Path(a.out))


if __name__ == "__main__":
    main()
