"""Experiments 3 and 4 and the whole-paper report, on real Ray, Ray Train, MLflow and Parquet: tiny runs,
with a human-response file the test writes, and without one."""
import csv
import re
import sys
from pathlib import Path

import pytest
from mlflow.tracking import MlflowClient

from conf import config_from_argv
from tasks.stimuli import ensure_datasets, read_dataset
from tasks.tracking import tracking_uri

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "flows"))
import boundary  # noqa: E402
import paper  # noqa: E402
import transfer  # noqa: E402

TINY = ["stimuli.n_test=6", "stimuli.n_transfer=4", "stimuli.n_boundary=3", "stimuli.n_train=40",
        "render.image_size=64", "render.view_size=64", "grid.sigma=[0,0.1]", "grid.phi=[0,40]",
        "physics.n_runs=3", "physics.force_scale=350", "physics.scenes_per_task=3", "vision.steps=200",
        "vision.burn_in=100", "vision.anneal_steps=50", "vision.thin=10", "cnn.networks=[lenet,alexnet_pretrained]",
        "cnn.sizes=[20,40]", "cnn.subsets=1", "cnn.epochs=1", "cnn.min_steps=3", "cnn.lenet_size=32",
        "cnn.warmup_steps=1", "cnn.checkpoint_steps=3", "cnn.batch_size=8"]


@pytest.fixture(scope="module")
def with_humans(tmp_path_factory, ray_session):
    root = tmp_path_factory.mktemp("paper")
    cfg = config_from_argv([f"data_root={root}", *TINY])
    ensure_datasets(cfg, ["test", "transfer3"], progress=False)
    ids = read_dataset(cfg, "test", ["scene_id"]).column(0).to_pylist()
    ids += read_dataset(cfg, "transfer3", ["scene_id"]).column(0).to_pylist()
    human = root / "human.csv"
    with open(human, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["scene_id", "n_responses", "n_fall"])
        for i, sid in enumerate(ids):
            w.writerow([sid, 10, i % 11])
    out = paper.main([f"data_root={root}", *TINY, f"human.responses={human}"])
    return root, out


def test_the_report_has_every_section_and_is_self_contained(with_humans):
    root, out = with_humans
    md = out["files"]["report_md"].read_text()
    for heading in ("## What was calibrated, on what", "## What could not be run here, and why",
                    "## Experiment 1", "### Table 2", "## Experiment 2", "## Experiment 3", "## Experiment 4",
                    "## Figure 4"):
        assert heading in md, heading
    assert "only to Table 1" in md and "physics.force_scale = 350" in md
    assert "alexnet_pretrained" in md and "cnn.pretrained_weights" in md  # said not run, and why
    assert "(94.2, " in md and "76.5" in md  # the paper's Table 1 and Table 3 numbers beside ours
    page = out["files"]["report_html"].read_text()
    assert page.count("data:image/png;base64,") >= 5  # Table 1, Figure 3, Exp 3, Exp 4, Figure 4
    assert not re.search(r"""src=["'](?!data:)""", page)  # nothing fetched from elsewhere
    client = MlflowClient(tracking_uri(config_from_argv([f"data_root={root}", *TINY])))
    exp = client.get_experiment_by_name("paper")
    runs = client.search_runs([exp.experiment_id], "tags.flow = 'paper'")
    parent = [r for r in runs if "mlflow.parentRunId" not in r.data.tags][0]
    assert {"report/report.md", "report/report.html"} <= {a.path for a in client.list_artifacts(parent.info.run_id,
                                                                                                 "report")}


def test_human_rows_and_correlations_appear_with_a_response_file(with_humans):
    root, out = with_humans
    assert "| Human |" in out["exp4"]["files"]["md"].read_text()
    table1 = out["exp1"]["files"]["table1_md"].read_text()
    assert "Pearson r with humans, IPE response = fraction of blocks moved" in table1
    assert "Pearson r with humans, IPE response = p_fall" in table1
    human_row = next(r for r in out["exp4"]["rows"] if r["model"] == "Human")
    assert 0 <= human_row["transfer3"] <= 100 and human_row["test"] == human_row["test"]  # judged, not NaN


def test_without_human_data_no_human_number_is_shown(with_humans):
    root, _ = with_humans
    out = boundary.main([f"data_root={root}", *TINY])  # reuses every stage; no human.responses given
    md = out["files"]["md"].read_text()
    assert "Human" not in md
    assert [r["model"] for r in out["rows"]][:1] == ["IPE (0.1, 40, x n/4)"]
    assert any(r["model"].startswith("LeNet") for r in out["rows"])
    assert out["unstable_rows"] and "barely unstable" in md
    t = transfer.main([f"data_root={root}", *TINY])
    assert "Human" not in t["files"]["md"].read_text().split("Published")[0]
    assert out["files"]["figure"].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
