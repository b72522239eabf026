"""Experiment 3, boundary cases: stable towers of visual instability 1 to 4, judged by the IPE at the
paper's chosen setting and by every CNN the data sweep trained (plus unstable towers that look stable).

Usage:
    python flows/boundary.py                        # laptop profile, ./data
    python flows/boundary.py profile=paper ray.address=auto data_root=/shared/physcene
    python flows/boundary.py --help

Run flows/data_sweep.py first for the CNN rows (missing ones are reported as not run, with the reason).
Writes DATA_ROOT/reports/boundary/<config digest>/ (boundary.md, boundary.csv, boundary_bars.png).
"""
import sys

from conf.cli import parse_cli
from tasks.experiments34 import run_boundary
from tasks.runtime import init_ray
from tasks.tracking import flow_run, ui_command


def main(argv=None):
    cfg = parse_cli(argv, __doc__)
    init_ray(cfg.ray)
    with flow_run(cfg, "boundary") as run:
        out = run_boundary(cfg, run)
    print(out["files"]["md"].read_text())
    print(f"artifacts: {out['folder']}\nMLflow run {run.run_id}; UI: {ui_command(cfg)}")
    return out


if __name__ == "__main__":
    main(sys.argv[1:])
