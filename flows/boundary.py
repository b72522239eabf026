"""Experiment 3, boundary cases: stable towers of visual instability 1 to 4, judged by the IPE at the
paper's chosen setting and by every CNN the data sweep trained; and, as in the paper, the CNNs alone on
unstable towers that look stable.

Usage:
    python flows/boundary.py                        # laptop profile, ./data
    python flows/boundary.py profile=paper ray.address=auto data_root=/shared/physcene
    python flows/boundary.py --help

Run flows/data_sweep.py first for the CNN rows (missing ones are reported as not run, with the reason).
Writes DATA_ROOT/reports/boundary/<config digest>/ (boundary.md, boundary.csv, boundary_bars.png,
ipe_predictions.parquet).
"""
import sys

from conf.cli import answer_early, run_script

answer_early(__name__, __doc__)  # --help and a bad key: answered before the imports below load torch and Ray

from tasks.experiments34 import BOUNDARY_SETS, run_boundary  # noqa: E402
from tasks.flowrun import report_flow  # noqa: E402


def main(argv=None):
    return report_flow(argv, __doc__, "boundary", run_boundary, BOUNDARY_SETS)


if __name__ == "__main__":
    run_script(main, sys.argv[1:])
