"""Experiment 4, transfer: Table 3 on 3-, 4- and 5-block towers. The IPE infers the number of blocks
and scales its force with it; the CNNs are those the data sweep trained on four-block towers.

Usage:
    python flows/transfer.py                        # laptop profile, ./data
    python flows/transfer.py profile=paper ray.address=auto data_root=/shared/physcene
    python flows/transfer.py --help

Run flows/data_sweep.py first for the CNN rows (missing ones are reported as not run, with the reason).
Writes DATA_ROOT/reports/transfer/<config digest>/ (table3.md, table3.csv, table3_bars.png,
ipe_predictions.parquet).
"""
import sys

from conf.cli import answer_early, run_script

answer_early(__name__, __doc__)  # --help and a bad key: answered before the imports below load torch and Ray

from tasks.experiments34 import TRANSFER_SETS, run_transfer  # noqa: E402
from tasks.flowrun import report_flow  # noqa: E402


def main(argv=None):
    return report_flow(argv, __doc__, "transfer", run_transfer, TRANSFER_SETS)


if __name__ == "__main__":
    run_script(main, sys.argv[1:])
