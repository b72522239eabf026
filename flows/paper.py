"""The whole paper: Experiments 1 to 4 in order, reusing whatever already exists, and one report that
puts every reproduced table and figure beside the published numbers.

Usage:
    python flows/paper.py                                   # laptop profile, ./data
    python flows/paper.py profile=paper ray.address=auto data_root=/shared/physcene
    python flows/paper.py cnn.pretrained_weights=/models/alexnet.pth human.responses=human.csv
    python flows/paper.py --help

Writes DATA_ROOT/reports/paper/<config digest>/report.md and report.html (self-contained, figures
embedded), also artifacts of the MLflow parent run (experiment 'paper').
"""
import sys
import time

from conf.cli import answer_early, checked, parse_cli, run_script

answer_early(__name__, __doc__)  # --help and a bad key: answered before the imports below load torch and Ray

from tasks import cnn  # noqa: E402
from tasks.paper import check_report, run_paper  # noqa: E402
from tasks.experiment1 import check_forces  # noqa: E402
from tasks.experiments34 import BOUNDARY_SETS, TRANSFER_SETS  # noqa: E402
from tasks.flowrun import check_ipe_inputs  # noqa: E402
from tasks.runtime import init_ray  # noqa: E402
from tasks.tracking import flow_run, ui_lines  # noqa: E402
from tasks.vision import check_vision  # noqa: E402


def check_inputs(cfg):
    check_forces(cfg)
    check_ipe_inputs(cfg, ["train", *cnn.EVAL_SETS])
    check_vision(cfg, (*BOUNDARY_SETS, *TRANSFER_SETS), full_ipe=True)  # Experiments 3 and 4 always infer
    cnn.plan(cfg)
    check_report(cfg)


def main(argv=None):
    cfg = parse_cli(argv, __doc__, check_inputs)  # every config error before any compute
    checked(init_ray, cfg.ray)  # an unreachable ray.address: exit 2 naming it
    checked(cnn.use_gpu, cfg)  # cnn.device=gpu on a cluster without enough GPUs: before any stage
    t0 = time.perf_counter()
    with flow_run(cfg, "paper") as run:
        out = run_paper(cfg, run)
    print(f"report: {out['files']['report_html']}\n        {out['files']['report_md']}")
    print(ui_lines(cfg, run))
    print("stage times: " + ", ".join(f"{k} {v:.0f}" for k, v in out["timings"].items()))
    print(f"done in {time.perf_counter() - t0:.0f} s")
    return out


if __name__ == "__main__":
    run_script(main, sys.argv[1:])
