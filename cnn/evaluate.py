"""Predictions of a trained network on a dataset, and the accuracies of Tables 2 and 3."""
from __future__ import annotations

import numpy as np
import torch

from cnn.data import Source, iter_in_order, to_input
from cnn.networks import FALLS


@torch.no_grad()
def predict(model, source: Source, image_size: int, batch_size: int = 128, device="cpu") -> dict:
    """{'scene_id', 'stable' (truth), 'p_fall' in [0, 1]} in scene order."""
    model.eval()
    ids, stable, p = [], [], []
    for x, y, sid in iter_in_order(source, image_size, batch_size, with_ids=True):
        probs = torch.softmax(model(to_input(x).to(device)), dim=1)[:, FALLS]
        p.append(probs.cpu().numpy().astype(np.float64))
        stable += (y == 0).tolist()
        ids += sid
    return {"scene_id": ids, "stable": np.array(stable, bool),
            "p_fall": np.concatenate(p) if p else np.zeros(0)}


def accuracy(stable, p_fall) -> dict:
    """Percent correct on all, stable and unstable scenes (a model says 'falls' when p_fall > 0.5)."""
    stable, fall = np.asarray(stable, bool), np.asarray(p_fall) > 0.5
    correct = fall != stable

    def pct(mask):
        return float(100.0 * correct[mask].mean()) if mask.any() else float("nan")
    return {"acc_all": pct(np.ones_like(stable)), "acc_stable": pct(stable), "acc_unstable": pct(~stable)}
