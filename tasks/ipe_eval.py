"""The IPE at the paper's chosen setting on any stimulus set (Experiments 3 and 4), and accuracy tables.

The full IPE infers each tower (and its number of blocks) from the three views, then runs the noisy
simulations at (grid.chosen_sigma, grid.chosen_phi) with the calibrated force; with
physics.force_per_block the force scales with the inferred number of blocks (phi x n / 4), the
paper's rule for Experiment 4. Cells are the grid stage's files, so reruns reuse them.
"""
from __future__ import annotations

import numpy as np
import pyarrow as pa

from conf import Config
from tasks.grid import run_grid
from tasks.physics import GEOMETRY_COLUMNS, perfect_scenes
from tasks.stimuli import ensure_datasets, geometry_fingerprint, read_dataset


def ipe_predictions(cfg: Config, name: str, model: str = "ipe", progress: bool = True) -> pa.Table:
    """Predictions of the IPE (model 'ipe': inferred geometry; 'ipe_perfect': true geometry) on a set."""
    ensure_datasets(cfg, [name], progress=progress)
    if model == "ipe":
        from tasks.vision import inferred_scenes
        scenes, digest, _, _ = inferred_scenes(cfg, name)
    else:
        scenes, digest = perfect_scenes(read_dataset(cfg, name, GEOMETRY_COLUMNS)), geometry_fingerprint(cfg, name)
    cell = (float(cfg.grid.chosen_sigma), float(cfg.grid.chosen_phi))
    pred = run_grid(cfg, scenes, model=model, force_scale=cfg.physics.force_scale, inputs_digest=digest,
                    cells=[cell], progress=progress)
    return pred.append_column("dataset", pa.array([name] * pred.num_rows))


def truth(cfg: Config, names) -> dict[str, bool]:
    """scene_id -> stable, over the named sets."""
    out = {}
    for name in names:
        t = read_dataset(cfg, name, ["scene_id", "stable"]).to_pydict()
        out.update(zip(t["scene_id"], t["stable"]))
    return out


def human_accuracy(human: dict[str, float], stable: dict[str, bool], scene_ids) -> dict | None:
    """Mean fraction of correct human answers over the scenes with responses (None when none have)."""
    ids = [s for s in scene_ids if s in human]
    if not ids:
        return None
    correct = np.array([1 - human[s] if stable[s] else human[s] for s in ids])
    st = np.array([stable[s] for s in ids])
    pct = lambda m: float(100 * correct[m].mean()) if m.any() else float("nan")  # noqa: E731
    return {"n": len(ids), "acc_all": pct(np.ones_like(st)), "acc_stable": pct(st), "acc_unstable": pct(~st)}
