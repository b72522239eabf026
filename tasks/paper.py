"""flows/paper.py's work: Experiments 1 to 4 in order under one MLflow parent run, then one report."""
from __future__ import annotations

import dataclasses
import time
from pathlib import Path

from conf import Config, ConfigError
from tasks import cnn, store
from tasks.experiment1 import run_experiment1
from tasks.experiments34 import cnn_predictions, run_boundary, run_transfer
from tasks.grid import MODEL_NAMES
from tasks.paper_report import human_scatter, limits, table2_rows, write_paper_report
from tasks.responses import human_fall_proportions
from tasks.stimuli import ensure_datasets
from tasks.tables import published_results
from tasks.tracking import FlowRun


def calibration_text(cfg: Config) -> str:
    path = Path(cfg.data_root) / "calibration" / "force_scale.json"
    literal = ("the literal grids are shown beside the calibrated ones in Experiment 1" if "literal" in cfg.grid.forces
               else "grid.forces leaves the literal grids out of this run")
    text = (f"Only the force scale was fitted, and only to Table 1 (least squares on its 25 accuracy cells): "
            f"physics.force_scale = {cfg.physics.force_scale:g} N per unit of phi (the literal reading is 1; "
            f"{literal}). Tables 2 and 3 were not used in the fit, but the IPE's rows of Table 2 are Table 1's "
            f"({cfg.grid.chosen_sigma:g}, {cfg.grid.chosen_phi:g}) cell on the same test set: where that is one "
            f"of the cells fitted, their 'all' is in-sample, and only its split into stable and unstable towers "
            f"is not. The CNN rows, Table 3 (its 4-block column is a set of its own), Experiment 3 and the "
            f"correlations with humans are out-of-sample. ")
    fit = store.read_json(path) if path.exists() else None
    other = _fit_differs(cfg, fit) if fit else None
    if fit and not other:
        same = abs(fit["force_scale"] - cfg.physics.force_scale) < 1e-9
        on = MODEL_NAMES[fit.get("model", "ipe_perfect")]  # fits before 2026-12-15 were all of the perfect IPE
        text += (f"The fit in {path} (of the {on}; {fit['n_scenes']} scenes, {fit['n_runs']} runs per cell) gave "
                 f"{fit['force_scale']:.2f} (RMSE {fit['rmse']:.2f} points)"
                 + (", the value used here." if same
                    else f", not the value used here: pass physics.force_scale={fit['force_scale']:.2f}."))
    elif fit:
        text += (f"The value comes from the config (see README, 'Calibration'); the fit in {path} was made with "
                 f"another configuration ({other}), so it is not cited here.")
    else:
        text += "The value comes from the config (see README, 'Calibration'); rerun flows/calibrate.py to refit."
    return text


def _fit_differs(cfg: Config, fit: dict) -> str:
    """What in the fit's recorded setting differs from this config ('' when nothing does)."""
    ours = {"profile": cfg.profile, "seed": cfg.seed, "n_scenes": cfg.stimuli.n_test, "n_runs": cfg.physics.n_runs,
            "sigma": list(cfg.grid.sigma), "phi": list(cfg.grid.phi)}
    out = [f"{k} {fit.get(k)!r}, here {v!r}" for k, v in ours.items() if k in fit and fit[k] != v]
    # the physics and world the fit simulated (recorded since 2026-12-15), key by key
    for section in ("physics", "world", "vision"):  # vision: a fit of the full IPE (--model=ipe)
        here = dataclasses.asdict(getattr(cfg, section))
        out += [f"{section}.{k} {v!r}, here {here[k]!r}" for k, v in (fit.get(section) or {}).items()
                if k in here and here[k] != v]
    return ", ".join(out)


def _unread(cfg: Config) -> dict[str, int]:
    """Scenes of each set the Bayesian vision could not read (left out of the full IPE's rows)."""
    from tasks.experiments34 import BOUNDARY_SETS, TRANSFER_SETS
    from tasks.vision import run_vision  # cached: reads the stored posteriors
    out = {}
    for name in ("test", *BOUNDARY_SETS, *TRANSFER_SETS):
        per_scene = run_vision(cfg, name, progress=False)[1]
        n = sum(s != "ok" for s in per_scene.column("status").to_pylist())
        if n:
            out[name] = n
    return out


def check_report(cfg: Config) -> None:
    """The report's Table 2 and Figure 5 read Experiment 1's grid of the full IPE at the chosen cell under
    the calibrated force: without them their IPE rows would be missing, so that is a config error (before
    any work)."""
    g = cfg.grid
    if g.chosen_sigma not in g.sigma or g.chosen_phi not in g.phi:
        raise ConfigError(f"grid.chosen_sigma ({g.chosen_sigma:g}) and grid.chosen_phi ({g.chosen_phi:g}) must be a cell "
                          f"of the grid for the paper's Table 2: grid.sigma is {list(g.sigma)}, grid.phi {list(g.phi)}")
    if "calibrated" not in g.forces:
        raise ConfigError(f"grid.forces: the paper's Tables 2-4 use the calibrated force; add calibrated to "
                          f"{list(g.forces)}")
    if "ipe" not in g.models:
        raise ConfigError(f"grid.models: the paper's Tables 1 and 2 and Figure 5 are the full IPE's (Bayesian "
                          f"vision); add ipe to {list(g.models)}")


def run_paper(cfg: Config, run: FlowRun, progress: bool = True) -> dict:
    check_report(cfg)
    t0, timings = time.perf_counter(), {}
    exp1 = run_experiment1(cfg, run, progress)
    timings["experiment1_s"] = time.perf_counter() - t0
    t = time.perf_counter()
    ensure_datasets(cfg, ["train", *cnn.EVAL_SETS], progress=progress)
    run.log_datasets(["train", *cnn.EVAL_SETS])
    sweep = cnn.run_sweep(cfg, run)
    cnn_files = cnn.write_reports(cfg, sweep, published_results())
    timings["experiment2_s"] = time.perf_counter() - t
    t = time.perf_counter()
    exp3 = run_boundary(cfg, run, progress)
    timings["experiment3_s"] = time.perf_counter() - t
    t = time.perf_counter()
    exp4 = run_transfer(cfg, run, progress)
    timings["experiment4_s"] = time.perf_counter() - t

    human, human_path = human_fall_proportions(cfg)
    cnn_pred, missing = cnn_predictions(cfg)
    # each figure is a PNG beside report.md (which links it) and embedded in report.html
    images = {"table1_heatmap.png": exp1["files"]["heatmap_png"].read_bytes(),
              "figure4_training_size.png": cnn_files["figure4"].read_bytes(),
              "figure6_boundary.png": exp3["files"]["figure"].read_bytes(),
              "table3_transfer.png": exp4["files"]["figure"].read_bytes()}
    sections = [
        ("exp1", "## Experiment 1: predicting falling blocks\n\n![Table 1 heat-maps](table1_heatmap.png)\n\n"
         + exp1["files"]["table1_md"].read_text().split("\n", 1)[1]
         + "\n### Table 2: the stable/unstable asymmetry\n\n"
         + table2_rows(cfg, exp1, human, exp1["stable"], cnn_files["table2_cnn_md"].read_text())),
        ("exp2", "## Experiment 2: limited training data (Figure 4)\n\n![Figure 4](figure4_training_size.png)\n"),
        ("exp3", "## Experiment 3 (Figure 6)\n\n![Experiment 3](figure6_boundary.png)\n\n"
         + exp3["files"]["md"].read_text().replace("## ", "### ")),
        ("exp4", "## Experiment 4 (Table 3)\n\n![Experiment 4](table3_transfer.png)\n\n"
         + exp4["files"]["md"].read_text().replace("## ", "### ")),
    ]
    if human is not None:
        scatter = human_scatter(cfg, exp1, cnn_pred, human)
        body = ("![Figure 5](figure5_humans.png)\n" if scatter else
                "No model's predictions share a judged scene with the human-response file at the chosen cell, "
                "so there is nothing to plot.\n")
        if scatter:
            images["figure5_humans.png"] = scatter
        sections.append(("human", f"## Figure 5: humans against the models\n\nHuman responses: {human_path}\n\n"
                         + body))
    folder = Path(cfg.data_root) / "reports" / "paper" / cfg.digest()
    from tasks.experiments34 import BOUNDARY_SETS, TRANSFER_SETS
    sets = dict.fromkeys(("test", *BOUNDARY_SETS, *TRANSFER_SETS))
    unjudged = [n for n in sets if human is not None and not any(k.startswith(f"{n}-") for k in human)]
    lines = limits(cfg, missing, human_path if human is not None else None,
                   sorted({r["train_size"] for r in sweep["records"]}), _unread(cfg), unjudged)
    files = write_paper_report(cfg, folder, sections, images, calibration_text(cfg), lines)
    for f in files.values():
        run.log_artifact(f, "report")
    timings["total_s"] = time.perf_counter() - t0
    run.log_metrics(timings)
    return {"files": files, "timings": timings, "folder": folder, "exp1": exp1, "exp3": exp3, "exp4": exp4}
