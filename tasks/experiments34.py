"""Experiments 3 (boundary cases) and 4 (transfer to 3, 4 and 5 blocks): the IPE at the chosen setting, the
CNNs that flows/data_sweep.py trained on four-block towers, and humans where a response file exists."""
from __future__ import annotations

import io
import math
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from cnn.report import one_answer, status
from conf import Config
from tasks import store
from tasks.grid import accuracy
from tasks.ipe_eval import human_accuracy, ipe_predictions, truth
from tasks.responses import human_fall_proportions
from tasks.tables import published_results, rows_csv
from tasks.tracking import FlowRun

BOUNDARY_SETS = ("boundary_vi1", "boundary_vi2", "boundary_vi3", "boundary_vi4")
# The columns 3, 4, 5 of Table 3. The paper generates 200 test images of 3 and of 5 blocks and does not
# say where its 4-block column comes from; its values differ from Table 2's in every row (humans too) and
# move in steps of 0.5 points like the other columns', so here it is a 200-image set of its own (the
# reference file's description reads it as the 4-block test set; the report says why not).
TRANSFER_SETS = ("transfer3", "transfer4", "transfer5")
NETWORK_NAMES = {"lenet": "LeNet", "alexnet": "AlexNet", "alexnet_pretrained": "AlexNet (P)"}


def cnn_predictions(cfg: Config) -> tuple[pa.Table | None, dict[str, str]]:
    """The predictions of every CNN the data sweep trained with this config (None if none has), with a
    `device` column (the device that trained each: a data root can hold both a GPU and a CPU training of
    one config, and which is read depends on the cluster), and why the others are missing."""
    from tasks.cnn import plan, trained_predictions
    trials, not_run = plan(cfg)
    parts, missing = [], dict(not_run)
    for t in trials:
        found = trained_predictions(cfg, t)
        if found is not None:
            table = pq.read_table(found[0])
            parts.append(table.append_column("device", pa.array([found[1]] * table.num_rows, pa.string())))
        else:
            missing[t.key] = "not trained yet: run flows/data_sweep.py with this config"
    return (pa.concat_tables(parts) if parts else None), missing


def cnn_device_tags(table: pa.Table | None) -> dict[str, str]:
    """The run's `cnn_devices` tag: which devices trained the CNN predictions it read ('cpu', 'gpu' or both)."""
    return {} if table is None else {"cnn_devices": ", ".join(sorted(set(table.column("device").to_pylist())))}


def _cnn_rows(table: pa.Table, sets, label_sizes) -> list[dict]:
    """Mean accuracy over each network's subsets, per evaluation set, for the sizes in label_sizes; and
    the row's status as in Table 2: how many of its models give one answer to every Experiment 1 test
    image. Such a model learnt nothing, yet it scores 100% on the all-stable boundary sets if that
    answer is 'stable'."""
    d = table.select(["dataset", "network", "train_size", "subset", "stable", "pred_fall"]).to_pydict()
    cols = {k: np.array(v) for k, v in d.items()}
    rows = []
    for net in dict.fromkeys(d["network"]):
        trained = sorted({s for n, s in zip(d["network"], d["train_size"]) if n == net})
        for size in label_sizes(trained):
            row = {"model": f"{NETWORK_NAMES.get(net, net)} ({size:,})", "kind": "cnn"}
            ours = (cols["network"] == net) & (cols["train_size"] == size)
            subsets = sorted(set(cols["subset"][ours]))

            def acc(sub, name):
                m = ours & (cols["subset"] == sub) & (cols["dataset"] == name)
                return accuracy(cols["pred_fall"][m], cols["stable"][m]) if m.any() else None
            for name in sets:
                accs = [a["acc_all"] for a in (acc(sub, name) for sub in subsets) if a]
                row[name] = float(np.mean(accs)) if accs else float("nan")
            tests = [a for a in (acc(sub, "test") for sub in subsets) if a]
            n_one = sum(one_answer({"test_acc_stable": a["acc_stable"], "test_acc_unstable": a["acc_unstable"]})
                        for a in tests)
            row["status"] = status({"n_one_answer": n_one, "n_models": len(subsets)})
            rows.append(row)
    return rows


def _ipe_note(cfg: Config) -> str:
    """What the IPE row assumes about the number of blocks, in both experiments (the paper's vision infers
    'position, height, and the number of blocks'; its Experiment 4 scales the force with that number)."""
    v = cfg.vision
    force = ("its force is phi x force_scale x n/4 of each posterior sample (physics.force_per_block, which "
             "applies in every experiment: 4 blocks get phi x force_scale)" if cfg.physics.force_per_block else
             "its force is phi x force_scale whatever the count (physics.force_per_block=false)")
    return f"The IPE infers the number of blocks ({v.min_blocks} to {v.max_blocks}); {force}."


def _status_notes(rows: list[dict]) -> list[str]:
    return [f"{r['model']}: {r['status']}; its accuracies here are no result." for r in rows
            if r.get("status", "trained") != "trained"]


def _sizes_shown(trained: list[int]) -> list[int]:
    """The largest training size, and 1,000 when trained (the paper's two rows)."""
    return sorted({max(trained), *([1000] if 1000 in trained else [])}, reverse=True)


def _ipe_and_human_rows(cfg: Config, sets, progress: bool, notes: list[str]) -> tuple[list[dict], pa.Table]:
    """The IPE's row and (with a response file) the humans' row; appends to `notes` how many scenes each
    cell rests on."""
    human, _ = human_fall_proportions(cfg)  # first: a missing or bad file stops before any work
    preds = [ipe_predictions(cfg, name, "ipe", progress) for name in sets]
    table = pa.concat_tables(preds)
    per_set = {name: truth(cfg, [name]) for name in sets}
    stable = {sid: st for t in per_set.values() for sid, st in t.items()}
    label = f"IPE ({cfg.grid.chosen_sigma:g}, {cfg.grid.chosen_phi:g}"
    label += ", x n/4)" if cfg.physics.force_per_block else ")"
    row = {"model": label, "kind": "ipe"}
    for name, p in zip(sets, preds):
        d = p.to_pydict()
        row[name] = accuracy(d["pred_fall"], [stable[s] for s in d["scene_id"]])["acc_all"]
    rows = [row]
    if human is not None:
        h = {"model": "Human", "kind": "human"}
        judged = []
        for name in sets:
            acc = human_accuracy(human, stable, per_set[name])  # every scene, read by the vision or not
            h[name] = acc["acc_all"] if acc else float("nan")
            judged.append(f"{name} {acc['n'] if acc else 0}")
        rows.append(h)
        notes.append("Human: scenes judged per set: " + ", ".join(judged) + " (a set the experiment did not show, "
                     "human.datasets, has none).")
    n_ipe = [f"{name} {p.num_rows}" for name, p in zip(sets, preds)]  # one row a scene: the chosen cell
    notes.append("IPE: scenes per set " + ", ".join(n_ipe) + " (a scene the vision could not read is left out).")
    return rows, table


def _markdown(title: str, rows: list[dict], sets, headers, published: dict[str, list] | None, notes) -> str:
    out = [f"## {title}", "", "| model | " + " | ".join(headers) + " |", "|---" * (len(headers) + 1) + "|"]
    for r in rows:
        cells = ["" if math.isnan(r[s]) else f"{r[s]:.1f}" for s in sets]
        out.append(f"| {r['model']} | " + " | ".join(cells) + " |")
    if published:
        out += ["", "Published (the paper):", "", "| model | " + " | ".join(headers) + " |",
                "|---" * (len(headers) + 1) + "|"]
        out += [f"| {k} | " + " | ".join(f"{v:.1f}" for v in vals) + " |" for k, vals in published.items()]
    out += [""] + [f"- {n}" for n in notes]
    return "\n".join(out) + "\n"


def bar_figure(rows: list[dict], sets, labels, title: str) -> bytes:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(1.6 + 1.3 * len(sets), 3.4))
    width = 0.8 / max(len(rows), 1)
    for i, r in enumerate(rows):
        ax.bar(np.arange(len(sets)) + (i - (len(rows) - 1) / 2) * width, [r[s] for s in sets], width, label=r["model"])
    ax.set_xticks(range(len(sets)), labels, fontsize=8)
    ax.set_ylim(0, 100)
    ax.set_ylabel("accuracy (%)")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=6, loc="lower left")
    buf = io.BytesIO()
    fig.tight_layout()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    return buf.getvalue()


def _log(run: FlowRun, experiment: str, rows, sets, files):
    """A child run per row, and the files under the artifact folder `experiment`: the paper flow logs
    both experiments into one parent run, whose children and files must not clash."""
    for r in rows:
        params = {"experiment": experiment, "model": r["model"], "kind": r["kind"],
                  **({"status": r["status"]} if "status" in r else {})}
        run.child(f"{experiment}: {r['model']}", params,
                  {f"acc_{s}": r[s] for s in sets if not math.isnan(r.get(s, math.nan))})
    for f in files.values():
        run.log_artifact(f, experiment)


def run_boundary(cfg: Config, run: FlowRun, progress: bool = True) -> dict:
    """Experiment 3: accuracy per visual-instability group (all stable), and the CNNs on unstable
    towers that look stable."""
    counts: list[str] = []
    rows, ipe_table = _ipe_and_human_rows(cfg, BOUNDARY_SETS, progress, counts)
    run.log_datasets(BOUNDARY_SETS)
    from tasks.vision import kernels_tags
    run.set_tags(kernels_tags(cfg, BOUNDARY_SETS))  # the full IPE's vision ran on every set
    cnn, missing = cnn_predictions(cfg)
    run.set_tags(cnn_device_tags(cnn))
    unstable_rows = []
    if cnn is not None:
        rows += _cnn_rows(cnn, BOUNDARY_SETS, _sizes_shown)
        unstable_rows = [r for r in _cnn_rows(cnn, ("boundary_unstable",), _sizes_shown)
                         if not math.isnan(r["boundary_unstable"])]
    folder = Path(cfg.data_root) / "reports" / "boundary" / cfg.digest()
    labels = [f"VI {s[-1]}" for s in BOUNDARY_SETS]
    notes = [f"{cfg.stimuli.n_boundary} stable towers per group, restricted camera (a stimulus camera within 15 "
             f"degrees of side-on to the critical offset); accuracy = % judged stable.", *counts, _ipe_note(cfg),
             "Paper (text): CNN accuracy barely changes across groups (LeNet 93% at VI 4); IPE and humans "
             "judge VI-4 piles as falling, and do better at lower instability."]
    notes += _status_notes(rows) + [f"not run: {k}: {v}" for k, v in missing.items()]
    md = _markdown("Experiment 3: boundary cases (accuracy %, stable towers)", rows, BOUNDARY_SETS, labels, None, notes)
    if unstable_rows:
        md += _markdown("CNNs on unstable towers that look stable (accuracy %)", unstable_rows,
                        ("boundary_unstable",), ["barely unstable"], None,
                        ["Paper (text): AlexNet, both kinds, >= 93% on such towers."])
    files = {"md": store.write_text(md, folder / "boundary.md"),
             "csv": store.write_text(rows_csv(rows + unstable_rows), folder / "boundary.csv"),
             "figure": store.write_bytes(bar_figure(rows, BOUNDARY_SETS, labels, "Experiment 3: stable towers by "
                                                    "visual instability"), folder / "boundary_bars.png"),
             "ipe_predictions": store.write_parquet(ipe_table, folder / "ipe_predictions.parquet")}
    unstable = {r["model"]: r["boundary_unstable"] for r in unstable_rows}
    _log(run, "boundary", [{**r, "boundary_unstable": unstable.get(r["model"], math.nan)} for r in rows],
         (*BOUNDARY_SETS, "boundary_unstable"), files)
    return {"rows": rows, "unstable_rows": unstable_rows, "files": files, "missing": missing, "folder": folder}


def run_transfer(cfg: Config, run: FlowRun, progress: bool = True) -> dict:
    """Experiment 4: Table 3, the 3-, 4- and 5-block test sets."""
    counts: list[str] = []
    rows, ipe_table = _ipe_and_human_rows(cfg, TRANSFER_SETS, progress, counts)
    run.log_datasets(TRANSFER_SETS)
    from tasks.vision import kernels_tags
    run.set_tags(kernels_tags(cfg, TRANSFER_SETS))
    cnn, missing = cnn_predictions(cfg)
    run.set_tags(cnn_device_tags(cnn))
    if cnn is not None:
        rows += _cnn_rows(cnn, TRANSFER_SETS, _sizes_shown)
    for r in rows:
        vals = [r[s] for s in TRANSFER_SETS]
        r["avg"] = float(np.mean(vals)) if not any(math.isnan(v) for v in vals) else float("nan")
    pub = published_results()["table3_transfer"]["rows"]
    folder = Path(cfg.data_root) / "reports" / "transfer" / cfg.digest()
    notes = [f"{cfg.stimuli.n_transfer} towers per set of 3, 4 and 5 blocks, each exactly half stable. The 4-block "
             "set is not the Experiment 1 test set: the paper's 4-block column differs from its Table 2 in every "
             "row, humans' too, in steps of 0.5 points as 200 images give (the published-results file describes "
             "it as the 4-block test set). CNNs trained on four-block towers only.",
             *counts, _ipe_note(cfg), "Nothing here was fitted: only the force scale was, on Table 1."]
    notes += _status_notes(rows) + [f"not run: {k}: {v}" for k, v in missing.items()]
    # how well the vision counted and placed the blocks: the IPE row is the full IPE whatever grid.models
    # says (that is Experiment 1's sweep), so its vision has run and is read from the cache
    from tasks.physics import test_geometry
    from tasks.vision import run_vision, vision_accuracy
    for name in TRANSFER_SETS:
        v = vision_accuracy(*run_vision(cfg, name, progress=False), test_geometry(cfg, name))
        run.log_metrics({f"vision_{name}_{k}": x for k, x in v.items()})
        notes.append(f"Bayesian vision, {name}: number of blocks right in {100 * v['n_blocks_right']:.1f}% of "
                     f"{v['scenes']} scenes; median horizontal error {100 * v['median_error_m']:.1f} cm.")
    cols = (*TRANSFER_SETS, "avg")
    md = _markdown("Experiment 4: transfer (Table 3, accuracy %)", rows, cols, ["3", "4", "5", "avg"], pub, notes)
    files = {"md": store.write_text(md, folder / "table3.md"), "csv": store.write_text(rows_csv(rows), folder / "table3.csv"),
             "figure": store.write_bytes(bar_figure(rows, TRANSFER_SETS, ["3 blocks", "4 blocks", "5 blocks"],
                                                    "Experiment 4: transfer"), folder / "table3_bars.png"),
             "ipe_predictions": store.write_parquet(ipe_table, folder / "ipe_predictions.parquet")}
    _log(run, "transfer", rows, cols, files)
    return {"rows": rows, "files": files, "missing": missing, "folder": folder}
