"""Experiment 1 from stimuli to tables: the stages behind flows/grid_sweep.py.

Stages, each reused when its output for the same inputs exists: stimuli (the test set), vision (one
posterior per scene, shared by every cell), physics (one file per model, force scale and cell), and
the report (Table 1 beside the paper, stable/unstable accuracy, a heat-map, human correlations when
a human-response file exists). Only this driver logs to MLflow.
"""
from __future__ import annotations

import time
from pathlib import Path

import pyarrow as pa

from conf import Config, ConfigError, load_config
from tasks import store
from tasks.grid import MODEL_NAMES, cell_accuracy, human_correlation, run_grid
from tasks.physics import GEOMETRY_COLUMNS, perfect_scenes
from tasks.responses import human_fall_proportions, read_responses
from tasks.stimuli import dataset_fingerprint, ensure_datasets, geometry_fingerprint, read_dataset
from tasks.tables import grid_markdown, heatmap_png, published_table1, published_table1_corr, rows_csv
from tasks.tracking import FlowRun

DATASET = "test"
# What Experiment 1 does not read: the CNNs, the behavioural experiment's design (its response file,
# human.responses, is read, and has a digest of its own), and the other datasets' sizes
UNREAD = ("cnn", "human", "stimuli.datasets", "stimuli.n_train", "stimuli.n_boundary", "stimuli.n_transfer")


def config_digest(cfg: Config) -> str:
    """The config digest of Experiment 1 (grid_sweep's tag and report folder): UNREAD at the profile's
    values, so the default profiles' digests are the plain config digest; the vision's keys too when
    grid.models leaves out the full IPE, the only model that reads them, and physics.force_scale when
    grid.forces leaves out the calibrated reading."""
    unread = (*UNREAD, *(() if "ipe" in cfg.grid.models else ("vision",)),
              *(() if "calibrated" in cfg.grid.forces else ("physics.force_scale",)))
    return cfg.digest(unread=unread, base=load_config(cfg.profile))


def force_scales(cfg: Config) -> dict[str, float]:
    """The readings in grid.forces: literal (1 N per unit phi), calibrated (physics.force_scale)."""
    scales = {"literal": 1.0, "calibrated": cfg.physics.force_scale}
    return {label: scales[label] for label in cfg.grid.forces}


def check_forces(cfg: Config) -> None:
    """Two readings of one scale (physics.force_scale=1 is the literal one) would be one grid twice, its rows
    twice in predictions.parquet."""
    scales = force_scales(cfg)
    if len(set(scales.values())) < len(scales):
        raise ConfigError("grid.forces: at physics.force_scale=1 the calibrated reading is the literal one (1 N "
                          "per unit phi); list only one of them")


def perceptions(cfg: Config, geometry: pa.Table, progress: bool) -> tuple[dict, dict]:
    """(model -> (scenes [(scene_id, towers)], digest of what the towers came from), how well the vision
    recovered the true towers: tasks.vision.vision_accuracy, empty without the full IPE)."""
    data = geometry_fingerprint(cfg, DATASET)
    out, vision = {"ipe_perfect": (perfect_scenes(geometry), data)}, {}
    if "ipe" in cfg.grid.models:
        from tasks.vision import inferred_scenes, vision_accuracy
        scenes, digest, samples, per_scene = inferred_scenes(cfg, DATASET)  # the vision once per scene
        vision = vision_accuracy(samples, per_scene, geometry)
        out["ipe"] = (scenes, digest)
    return {m: out[m] for m in cfg.grid.models}, vision


def run_experiment1(cfg: Config, run: FlowRun, progress: bool = True) -> dict:
    timings = {}
    human, human_path = human_fall_proportions(cfg)  # first: a missing or bad file stops before any work
    t = time.perf_counter()
    ensure_datasets(cfg, [DATASET], progress=progress)
    dataset = read_dataset(cfg, DATASET)  # once: its geometry here, all of it for the content digest
    geometry = dataset.select(GEOMETRY_COLUMNS)
    stable = dict(zip(geometry.column("scene_id").to_pylist(), geometry.column("stable").to_pylist()))
    # the recipe the set was made by, and what its files hold (the images and towers the models read)
    run.set_tags({f"input.{DATASET}": dataset_fingerprint(cfg, DATASET), "n_scenes": len(stable),
                  f"input.{DATASET}.content": store.table_digest(dataset, ["scene_id"])})
    run.log_datasets([DATASET])
    timings["stimuli_s"] = time.perf_counter() - t

    t = time.perf_counter()
    models, vision = perceptions(cfg, geometry, progress)
    timings["vision_s"] = time.perf_counter() - t
    if vision:
        run.log_metrics({f"vision_{k}": v for k, v in vision.items()})
        from tasks.vision import kernels_tags
        run.set_tags(kernels_tags(cfg, [DATASET]))
    published, published_corr = published_table1(), published_table1_corr()

    grids, preds = {}, []
    t = time.perf_counter()
    for model, (scenes, digest) in models.items():
        for label, scale in force_scales(cfg).items():
            pred = run_grid(cfg, scenes, model=model, force_scale=scale, inputs_digest=digest, progress=progress)
            rows = cell_accuracy(pred, stable)
            if human is not None:
                r_fall = human_correlation(pred, human, "p_fall")
                r_moved = human_correlation(pred, human, "moved_fraction")
                for r in rows:
                    r["human_r_p_fall"] = r_fall.get((r["sigma"], r["phi"]))
                    r["human_r_moved"] = r_moved.get((r["sigma"], r["phi"]))
            for r in rows:
                r["paper_acc_all"] = published.get((r["sigma"], r["phi"]))
                if human is not None:
                    r["paper_human_r_min"] = published_corr.get((r["sigma"], r["phi"]))
            grids[(model, label)] = rows
            preds.append(pred)
    timings["physics_s"] = time.perf_counter() - t

    predictions = pa.concat_tables(preds)
    # what we computed, each prediction too (a p_fall that moves but stays on its side of 0.5 changes no
    # accuracy): not the published numbers beside them (another PUBLISHED_RESULTS is no new result)
    ours = {f"{m}/{l}": [{k: v for k, v in r.items() if not k.startswith("paper_")} for r in rows]
            for (m, l), rows in grids.items()}
    results_digest = store.recipe_digest({
        "tables": ours, "vision": vision,
        "predictions": store.table_digest(predictions, ["model", "force_scale", "sigma", "phi", "scene_id"])})
    folder = Path(cfg.data_root) / "reports" / "grid_sweep" / config_digest(cfg)
    judged = _judged(human_path, stable) if human is not None else None
    if judged is not None:
        run.log_metrics({"human_scenes_judged": judged["scenes"], "human_responses": judged["responses"]})
    files = write_report(cfg, folder, grids, predictions, human_path if human is not None else None, vision, judged)
    for (model, label), rows in grids.items():
        for r in rows:
            params = {"model": model, "force": label, "force_scale": force_scales(cfg)[label],
                      "sigma": r["sigma"], "phi": r["phi"], "n_runs": cfg.physics.n_runs, "n_scenes": r["n"]}
            metrics = {k: r[k] for k in ("acc_all", "acc_stable", "acc_unstable", "human_r_p_fall", "human_r_moved")
                       if r.get(k) is not None}
            run.child(f"{model}-{label}-s{r['sigma']:g}-p{r['phi']:g}", params, metrics)
    for f in files.values():
        run.log_artifact(f, "report")
    return {"grids": grids, "files": files, "results_digest": results_digest, "timings": timings,
            "predictions": predictions, "stable": stable, "vision": vision,
            "human": str(human_path) if human is not None else None, "folder": folder}


def _judged(human_path: Path, stable: dict) -> dict:
    """How much of the test set the human-response file covers: the correlations rest on those scenes."""
    counts = [n for sid, n, _ in read_responses(human_path) if sid in stable and n]  # valid responses a scene
    return {"scenes": len(counts), "of": len(stable), "responses": sum(counts), "min": min(counts, default=0),
            "max": max(counts, default=0)}


def _scene_counts(grids: dict) -> str:
    """'N test scenes', or per grid when they differ (the full IPE leaves out scenes its vision could not
    read)."""
    counts = {f"{m} ({l})": rows[0]["n"] for (m, l), rows in grids.items() if rows}
    if len(set(counts.values())) == 1:
        return f"{next(iter(counts.values()))} test scenes"
    return "test scenes: " + ", ".join(f"{k} {v}" for k, v in counts.items())


def _per_block(cfg: Config) -> str:
    """The sentence on physics.force_per_block, naming whose count of blocks each model run reads."""
    if not cfg.physics.force_per_block:
        return "."
    whose = {"ipe": "each posterior sample's for the full IPE", "ipe_perfect": "the true tower's for the perfect IPE"}
    return (". The force also scales with the number of blocks a run starts from, x n/4 ("
            + "; ".join(whose[m] for m in cfg.grid.models) + "; physics.force_per_block; 4 blocks: x 1).")


def write_report(cfg: Config, folder: Path, grids: dict, predictions: pa.Table, human_path,
                 vision: dict | None = None, judged: dict | None = None) -> dict[str, Path]:
    published = published_table1()
    readings = {"literal": "literal = phi in Newtons",
                "calibrated": f"calibrated = phi x {cfg.physics.force_scale:g} N (physics.force_scale, fitted to "
                              f"Table 1 only by flows/calibrate.py)"}
    all_rows = [{"model": m, "force": l, **r} for (m, l), rows in grids.items() for r in rows]
    md = [f"# Experiment 1: the IPE's sigma x phi grid ({cfg.profile} profile)", "",
          f"{_scene_counts(grids)}, {cfg.physics.n_runs} noisy simulations per scene and cell. "
          f"Accuracy in %; each cell reads `ours (paper, ours - paper)`. Force: "
          + "; ".join(readings[label] for label in cfg.grid.forces) + _per_block(cfg), ""]
    if vision:
        md += [f"Bayesian vision on these {vision['scenes']} scenes: number of blocks right in "
               f"{100 * vision['n_blocks_right']:.1f}%; horizontal error of each block's posterior mean: median "
               f"{100 * vision['median_error_m']:.1f} cm, 90th percentile {100 * vision['p90_error_m']:.1f} cm.", ""]
    for (model, label), rows in grids.items():
        name = MODEL_NAMES[model]
        md.append(grid_markdown(rows, "acc_all", f"{name}, {label} force: accuracy, all towers", published))
        md.append(grid_markdown(rows, "acc_stable", f"{name}, {label} force: accuracy on stable towers"))
        md.append(grid_markdown(rows, "acc_unstable", f"{name}, {label} force: accuracy on unstable towers"))
        if human_path is not None:
            # the paper's IPE response for humans is the fraction of blocks that moved (its Figure 5); its
            # Table 1 shades each cell by that correlation's bin
            md.append(grid_markdown(rows, "human_r_moved", f"{name}, {label} force: Pearson r with humans, "
                                    "IPE response = fraction of blocks moved (the paper's shading bin beside)",
                                    digits=2, bound=published_table1_corr()))
            md.append(grid_markdown(rows, "human_r_p_fall", f"{name}, {label} force: Pearson r with humans, "
                                    "IPE response = p_fall", digits=2))
    if human_path is None:
        md.append("Human responses: none configured (human.responses), so no human figures are shown.")
    else:
        line = f"Human responses: {human_path}"
        if judged is not None:
            line += (f": {judged['scenes']} of the {judged['of']} test scenes judged, {judged['responses']} valid "
                     f"responses in all ({judged['min']} to {judged['max']} a scene); each r is over the judged "
                     f"scenes its model predicted.")
            if judged["scenes"] < judged["of"]:
                line += " Only part of the test set is judged: the correlations rest on those scenes alone."
        md.append(line)
    files = {
        "table1_md": store.write_text("\n".join(md) + "\n", folder / "table1.md"),
        "table1_csv": store.write_text(rows_csv(all_rows), folder / "table1.csv"),
        "heatmap_png": store.write_bytes(heatmap_png({f"{m} ({l})": rows for (m, l), rows in grids.items()}),
                                         folder / "table1_heatmap.png"),
        "predictions": store.write_parquet(predictions, folder / "predictions.parquet"),
    }
    return files
