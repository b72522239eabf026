"""Would a looser solver tolerance buy speed without changing the falls?

The solver is most of a step's cost, and fewer solver iterations change outcomes (the physics issue). The
iterations are already adaptive: pybullet stops a step's solver once its residual is below
solverResidualThreshold (1e-7 by default; at most numSolverIterations, 50). This script runs
bench_physics.py's towers, noise and force directions, all 200 steps from a fresh world (its naive run),
at pybullet's default tolerance (the reference) and at each looser one, in both coordinate models, and
prints the ms a simulation and the share of runs whose fall agrees with the reference. Beside them, the
noise floor: the reference started 1 um to the side, what chaos alone changes. A tolerance is a lever
only if its agreement stays at the noise floor (and at least the 99.5% the issue asks).

    .venv/bin/python benchmarks/solver_tolerance.py [--towers 300] [--out benchmarks/results/solver_tolerance.json]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from conf.config import PhysicsConf  # noqa: E402
from ipe import physics as ph  # noqa: E402
from ipe.seeding import rng_for  # noqa: E402
from ipe.world import offset_sd_for, sample_tower  # noqa: E402
from tasks.store import write_json  # noqa: E402
from bench_physics import SHIFT, naive_once  # noqa: E402  (its naive run: fresh world, all 200 steps)

DEFAULT = 1e-7  # pybullet's solverResidualThreshold
LOOSER = (1e-6, 1e-5, 1e-4, 1e-3)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--towers", type=int, default=300)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "solver_tolerance.json"))
    a = ap.parse_args(argv)
    scale = float(PhysicsConf().force_scale)
    p, world = ph.PhysicsParams(force_scale=scale), ph._World()
    rng = rng_for("bench_physics", "towers")  # bench_physics.py's towers and draws
    towers = [sample_tower(rng, 4, offset_sd_for(4)) for _ in range(a.towers)]
    settings = {"sigma=0.1 phi=0": (0.1, 0.0), "sigma=0 phi=40 calibrated": (0.0, 40 * scale),
                "sigma=0.1 phi=40 calibrated": (0.1, 40 * scale)}
    thresholds = (DEFAULT, *LOOSER)
    out = {"towers": a.towers, "force_scale": scale, "default_threshold": DEFAULT, "models": {}}
    for model, maximal in (("multibodies", False), ("maximal", True)):
        rows = {}
        for label, (sigma, newtons) in settings.items():
            seconds = dict.fromkeys(thresholds, 0.0)
            agree = dict.fromkeys((*LOOSER, "noise floor"), 0)
            for i, (bx, by) in enumerate(towers):
                noise, angles = ph._run_draws(rng_for("bench_physics", i, 0, sigma, newtons), len(bx), sigma, p)
                start = ph.start_positions(bx + noise[:, 0], by + noise[:, 1], p.block_size)
                fell = {}
                for thr in thresholds:  # interleaved, so the host's drift in speed hits every tolerance alike
                    t0 = time.perf_counter()
                    fell[thr] = naive_once(start, angles, newtons, p, world, maximal,
                                           {"solverResidualThreshold": thr})[0]
                    seconds[thr] += time.perf_counter() - t0
                for thr in LOOSER:
                    agree[thr] += fell[thr] == fell[DEFAULT]
                agree["noise floor"] += naive_once(start + (SHIFT, 0.0, 0.0), angles, newtons, p, world, maximal,
                                                   {"solverResidualThreshold": DEFAULT})[0] == fell[DEFAULT]
            n = len(towers)
            rows[label] = {"ms_default": 1e3 * seconds[DEFAULT] / n, "noise_floor": agree["noise floor"] / n,
                           "looser": {f"{thr:g}": {"ms": 1e3 * seconds[thr] / n,
                                                   "speedup": seconds[DEFAULT] / seconds[thr],
                                                   "agreement": agree[thr] / n} for thr in LOOSER}}
            r = rows[label]
            print(f"{model:11s} {label:28s} default {r['ms_default']:5.2f} ms, noise floor "
                  f"{100 * r['noise_floor']:5.1f}%", flush=True)
            for thr, v in r["looser"].items():
                print(f"{'':41s}{thr:>6s}: {v['ms']:5.2f} ms x{v['speedup']:.2f}, same fall "
                      f"{100 * v['agreement']:5.1f}%", flush=True)
        out["models"][model] = rows
    write_json(out, Path(a.out))


if __name__ == "__main__":
    main()
