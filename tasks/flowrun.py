"""The body shared by the report-writing flows: parse, start Ray, one MLflow parent run, print."""
from __future__ import annotations

from conf.cli import checked, parse_cli
from tasks.preflight import preflight
from tasks.responses import check_responses
from tasks.runtime import init_ray
from tasks.tracking import flow_run, ui_lines
from tasks.vision import check_vision


def check_ipe_inputs(cfg, datasets=("test",), full_ipe: bool | None = None) -> None:
    """For parse_cli in the flows that run the IPE on `datasets`: the preflight, the human-response file
    and the vision settings (full_ipe None: checked when grid.models has ipe)."""
    preflight(cfg, datasets)
    check_responses(cfg)
    check_vision(cfg, datasets, full_ipe)


def check_report_inputs(cfg, datasets) -> None:
    """Experiments 3 and 4: the full IPE always runs, and the CNNs the data sweep trained are read."""
    from tasks import cnn
    check_ipe_inputs(cfg, datasets, full_ipe=True)
    cnn.plan(cfg)


def report_flow(argv, doc: str, flow: str, work, datasets, report: str = "md") -> dict:
    """Runs work(cfg, run) on `datasets` under a parent run named `flow`; prints its report file and
    where things are. Every config error (IPE, vision, CNN plan, devices) before any stage runs."""
    from tasks import cnn
    cfg = parse_cli(argv, doc, lambda c: check_report_inputs(c, datasets))
    checked(init_ray, cfg.ray)  # an unreachable ray.address: exit 2 naming it
    checked(cnn.use_gpu, cfg)  # cnn.device=gpu on a cluster without enough GPUs
    with flow_run(cfg, flow) as run:
        out = work(cfg, run)
    print(out["files"][report].read_text())
    print(f"artifacts: {out['folder']}\n{ui_lines(cfg, run)}")
    return out
