"""Fit the force scale (Newtons per unit of phi) so that the IPE's accuracy grid matches Table 1.

Usage:
    python flows/calibrate.py [profile=laptop] [data_root=DIR] [key=value ...] [--lo=30] [--hi=3000]
                              [--coarse=6] [--refine=4] [--model=ipe_perfect|ipe]

Why: read literally (force_scale = 1: phi = 35..50 N on 500 kg blocks, friction 0.2) the force changes
almost nothing (sliding the bottom block needs ~3,900 N), yet Table 1's accuracy falls from 94% to 64%
along phi. Only force_scale is fitted (1-D: a coarse log-spaced grid over [lo, hi], then golden-section
refinement in log scale), by least squares on Table 1's 25 accuracy points, using the Experiment 1 test
set: by default its true geometry (perfect perception, --model=ipe_perfect), which keeps the force scale
apart from the vision's settings; --model=ipe fits the full IPE (Bayesian vision), the model Table 1
reports (docs/calibration.md compares the two fits). Tables 2 and 3 are not used. Every run's draws
depend on (scene, run, sigma, phi), not on the scale: common random numbers make the loss a smooth
function of the scale. The phi = 0 column does not depend on the scale and is simulated once.
Each evaluation is a grid of tasks.grid.run_grid, stored cell by cell: a killed calibration rerun
with the same config simulates only the cells it had not finished, and grid_sweep reuses the literal
scale's grid (and the fitted one's, given exactly that physics.force_scale).

Note: Table 1's sigma = 0 row is not 100% at phi = 0 because the paper's IPE simulated *inferred*
geometry (Bayesian vision); with perfect perception ours is ~100% there. That gap is reported, not tuned.
In every experiment the force also scales with the tower, as the paper states for Experiment 4:
phi * force_scale * n_blocks / 4 (physics.force_per_block), n_blocks of the tower each run starts from
(x1 for the four-block towers of Table 1, unless the full IPE infers another count).

Writes DATA_ROOT/calibration/force_scale.json and .md (atomically) and logs an MLflow run
(experiment "calibrate") from this driver only. grid.models, grid.forces and physics.force_scale are
refused here: calibrate fits the scale, for the one model --model names, beside the literal reading.
"""
from __future__ import annotations

import math
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from conf import ConfigError, config_from_argv  # noqa: E402
from conf.cli import checked, help_if_asked, run_script  # noqa: E402

if __name__ == "__main__":  # --help: answered before the imports below load Ray and pybullet
    help_if_asked(sys.argv[1:], __doc__)

from tasks.calibration import NOT_READ, calibrate, markdown, table1  # noqa: E402
from tasks.grid import MODEL_NAMES  # noqa: E402
from tasks.preflight import preflight  # noqa: E402
from tasks.runtime import init_ray  # noqa: E402
from tasks.vision import check_vision  # noqa: E402



def main(argv: list[str]) -> int:
    help_if_asked(argv, __doc__)
    opts = {"lo": 30.0, "hi": 3000.0, "coarse": 6.0, "refine": 4.0, "model": "ipe_perfect"}
    rest = []
    for a in argv:
        if a.startswith("--"):
            key, eq, value = a[2:].partition("=")
            if key not in opts:
                raise ConfigError(f"--{key}: unknown option; options: {', '.join('--' + k for k in opts)}")
            if not eq:
                raise ConfigError(f"--{key}: give its value with '=', e.g. --{key}={opts[key]:g}")
            if key == "model":
                if value not in MODEL_NAMES:
                    raise ConfigError(f"--model: {value!r} is not a model; choose from {', '.join(MODEL_NAMES)}")
                opts[key] = value
                continue
            try:
                opts[key] = float(value)
            except ValueError:
                raise ConfigError(f"--{key}: expected a number, got {value!r}") from None
            if not math.isfinite(opts[key]):  # nan passes every comparison below, inf searches to inf
                raise ConfigError(f"--{key}: expected a finite number, got {value!r}")
            if key in ("coarse", "refine") and not opts[key].is_integer():
                raise ConfigError(f"--{key}: expected a whole number of points, got {value!r}")
        else:
            rest.append(a)
    for a in rest:  # grid_sweep's keys that calibrate does not read: silently ignored, they misled
        key = a.split("=", 1)[0]
        if key in NOT_READ:
            raise ConfigError(f"{key}: calibrate does not read it: {NOT_READ[key]}")
    if not 0 < opts["lo"] < opts["hi"]:
        raise ConfigError(f"--lo, --hi: need 0 < lo < hi, got {opts['lo']}, {opts['hi']}")
    if opts["coarse"] < 3 or opts["refine"] < 0:
        raise ConfigError("--coarse must be >= 3 and --refine >= 0")
    cfg = config_from_argv(rest)
    preflight(cfg, ["test"])
    if opts["model"] == "ipe":
        check_vision(cfg, ["test"], True)
    target = table1(cfg)  # the grid must be Table 1's: before Ray starts
    init_ray(cfg.ray)  # before the stimuli may be made: ray.address is honoured, and an unreachable one named
    result, js, md, run_id = calibrate(cfg, opts, target)
    print(markdown(cfg, result))
    print(f"wrote {js} and {md}; MLflow run {run_id} (experiment 'calibrate')")
    # the exact value: grid_sweep reuses the fitted grid only at the very scale it was simulated with
    print(f"to use it: physics.force_scale={result['force_scale']!r} on the command line, or in "
          "conf/<profile>.yaml (this exact value reuses the fitted grid; a rounded one is simulated anew)")
    return 0


if __name__ == "__main__":
    sys.exit(run_script(checked, main, sys.argv[1:]))  # a ConfigError: exit 2 with one line, as every flow
