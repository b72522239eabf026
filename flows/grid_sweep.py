"""Experiment 1 end to end: the IPE's sigma x phi grid, from stimuli to Table 1, tracked in MLflow.

Usage:
    python flows/grid_sweep.py                                   # laptop profile, ./data
    python flows/grid_sweep.py profile=paper ray.address=auto data_root=/shared/physcene
    python flows/grid_sweep.py grid.sigma=[0,0.1] grid.phi=[0,40] # a smaller grid
    python flows/grid_sweep.py tracking.uri=http://mlflow:5000 tracking.scheduled=true
    python flows/grid_sweep.py --help                            # every key, default and meaning

Makes or reuses the test stimuli, runs the vision once per scene, simulates every cell for the full
IPE and the perfect-perception IPE with the literal and the calibrated force, and writes
DATA_ROOT/reports/grid_sweep/<config digest>/ (table1.md, table1.csv, table1_heatmap.png,
predictions.parquet). Finished stages are reused: a rerun of the same config takes seconds, an
added sigma computes only its cells, and a killed run picks up where it stopped.
"""
import sys
import time

from conf.cli import answer_early, checked, parse_cli, run_script

answer_early(__name__, __doc__)  # --help and a bad key: answered before the imports below load Ray

from tasks.experiment1 import check_forces, config_digest, run_experiment1  # noqa: E402
from tasks.flowrun import check_ipe_inputs  # noqa: E402
from tasks.runtime import init_ray  # noqa: E402
from tasks.tracking import flow_run, ui_lines  # noqa: E402

# what results_digest covers: 2, the tables, the vision's accuracy and every prediction (1: the tables)
RESULTS_DIGEST_KIND = "2"


def main(argv=None):
    cfg = parse_cli(argv, __doc__, lambda c: (check_forces(c), check_ipe_inputs(c)))
    checked(init_ray, cfg.ray)  # an unreachable ray.address: exit 2 naming it
    t0 = time.perf_counter()
    with flow_run(cfg, "grid_sweep", config_digest=config_digest(cfg)) as run:
        out = run_experiment1(cfg, run)
        previous = run.previous_run()
        # a previous run whose digest covers other things (before predictions were in it) is not compared
        comparable = previous is not None and previous.data.tags.get("results_digest_kind") == RESULTS_DIGEST_KIND
        changed = comparable and previous.data.tags.get("results_digest") != out["results_digest"]
        # none: a first run has nothing to compare with; unknown: the previous one cannot be compared
        verdict = "none" if previous is None else str(changed).lower() if comparable else "unknown"
        run.set_tags({"results_digest": out["results_digest"], "results_digest_kind": RESULTS_DIGEST_KIND,
                      "results_changed": verdict,
                      "previous_run": previous.info.run_id if previous is not None else "none"})
        run.log_metrics({k: v for k, v in out["timings"].items()} | {"wall_s": time.perf_counter() - t0})
    print(out["files"]["table1_md"].read_text())
    if changed:
        print(f"NOTE: results differ from the previous run of this config ({previous.info.run_id}): "
              f"tagged results_changed=true")
    elif previous is not None and not comparable:
        print(f"NOTE: the previous run of this config ({previous.info.run_id}) has a results digest of an "
              f"older kind: not compared (results_changed=unknown)")
    print(f"artifacts: {out['folder']}")
    print(ui_lines(cfg, run))
    print(f"done in {time.perf_counter() - t0:.1f} s")
    return out


if __name__ == "__main__":
    run_script(main, sys.argv[1:])
