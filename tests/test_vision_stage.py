"""The vision stage on real Ray: chunked, written as chunks return, resumed after a kill."""
import os
import platform
import subprocess
import sys
from pathlib import Path

import pyarrow as pa
import pyarrow.compute as pc
import pytest

from conf import config_from_argv
from tasks.vision import posterior_digest, report_unread, run_vision, vision_accuracy, vision_dir

ROOT = Path(__file__).resolve().parents[1]
ARGS = ["stimuli.n_test=6", "render.image_size=64", "render.view_size=64", "vision.steps=200",
        "vision.burn_in=100", "vision.anneal_steps=50", "vision.thin=10", "vision.scenes_per_task=2"]


def test_chunks_resume_and_give_the_same_posterior(tmp_path, ray_session):
    cfg = config_from_argv([f"data_root={tmp_path}", *ARGS])
    samples, scenes = run_vision(cfg, "test", progress=False)
    assert scenes.num_rows == 6 and set(scenes.column("status").to_pylist()) == {"ok"}
    assert set(samples.column("scene_id").to_pylist()) == set(scenes.column("scene_id").to_pylist())
    folder = vision_dir(cfg, "test")
    markers = sorted(folder.glob("chunk-*.scenes.parquet"))
    assert len(markers) == 3
    kept = {p: p.stat().st_mtime_ns for p in markers[:2]}
    markers[2].unlink()  # as if killed before the last chunk finished
    samples2, scenes2 = run_vision(cfg, "test", progress=False)
    assert {p: p.stat().st_mtime_ns for p in kept} == kept  # only the missing chunk ran again
    assert samples2.equals(samples) and scenes2.equals(scenes)

    # another chunk size (a cluster run, say) reads the same chunks and infers nothing: a chain does not
    # see its chunk-mates
    other = config_from_argv([f"data_root={tmp_path}", *ARGS, "vision.scenes_per_task=4"])
    before = {p: p.stat().st_mtime_ns for p in folder.iterdir()}
    samples3, scenes3 = run_vision(other, "test", progress=False)
    assert vision_dir(other, "test") == folder and {p: p.stat().st_mtime_ns for p in folder.iterdir()} == before
    assert samples3.equals(samples) and scenes3.equals(scenes)
    # so the posterior's name, which keys the full IPE's physics, leaves the chunking out
    assert posterior_digest(other, "test") == posterior_digest(cfg, "test")
    # a larger set infers only its new scenes, in chunks of its own size (capped at an even share of the
    # 2 CPUs: 4 new scenes, 2 a chunk); the old ones are read as they were
    grown = config_from_argv([f"data_root={tmp_path}", *ARGS, "stimuli.n_test=10", "vision.scenes_per_task=3"])
    samples4, scenes4 = run_vision(grown, "test", progress=False)
    assert sorted(p.name for p in folder.glob("chunk-*.scenes.parquet"))[-1] == "chunk-0000008-0000010.scenes.parquet"
    assert scenes4.slice(0, 6).equals(scenes) and scenes4.num_rows == 10
    assert samples4.filter(pc.less(samples4.column("scene_id"), "test-000006")).equals(samples)
    assert posterior_digest(grown, "test") != posterior_digest(cfg, "test")  # another set: other physics cells
    # ... and the same result as a fresh inference of the larger set in one chunking: 64 scenes a task
    # would leave a CPU idle, so the 10 scenes are 2 tasks of 5
    fresh = config_from_argv([f"data_root={tmp_path / 'fresh'}", *ARGS, "stimuli.n_test=10",
                              "vision.scenes_per_task=64"])
    s5, r5 = run_vision(fresh, "test", progress=False)
    assert s5.equals(samples4) and r5.equals(scenes4)
    assert sorted(p.name for p in vision_dir(fresh, "test").glob("chunk-*.scenes.parquet")) == \
        ["chunk-0000000-0000005.scenes.parquet", "chunk-0000005-0000010.scenes.parquet"]
    for arg in ("vision.steps=300", "seed=1", "render.view_size=32", "render.view_step_deg=40",
                "render.cam_r_mean=12", "vision.resolution=32"):
        assert posterior_digest(config_from_argv([f"data_root={tmp_path}", *ARGS, arg]), "test") != \
            posterior_digest(cfg, "test"), arg
    # what only the stimulus image depends on (the vision reads the three fixed views), and the default
    # resolution spelled out, name the same posterior
    for arg in ("render.image_size=32", "render.fov_deg=30", "render.roll_sd_deg=1", "render.cam_r_sd=0.1",
                "render.target_sd=0.1", "vision.resolution=64"):
        assert posterior_digest(config_from_argv([f"data_root={tmp_path}", *ARGS, arg]), "test") == \
            posterior_digest(cfg, "test"), arg


def test_each_chunk_records_the_kernels_that_computed_it(tmp_path, ray_session):
    """A posterior resumed on a node of another CPU family can differ in the last bits (README): the
    flows' runs show which BLAS kernels computed each set's chunks, read from the chunk files."""
    import pyarrow.parquet as pq
    from tasks.runtime import blas_kernels
    from tasks.vision import KERNELS_KEY, kernels_tags
    cfg = config_from_argv([f"data_root={tmp_path}", *ARGS, "stimuli.n_test=2", "vision.scenes_per_task=1"])
    run_vision(cfg, "test", progress=False)
    here = blas_kernels()  # the Ray workers run on this machine, with this environment
    blas, family = here.split(" ", 1)[0].split(":")
    if blas == "openblas":  # numpy's wheels bring OpenBLAS, which names the kernel family it picked
        assert family not in ("", "unknown", "None"), here
    assert kernels_tags(cfg, ["test"]) == {"vision_kernels.test": here}
    first, second = sorted(vision_dir(cfg, "test").glob("chunk-*.scenes.parquet"))
    table = pq.read_table(second)
    pq.write_table(table.replace_schema_metadata({KERNELS_KEY: "openblas:Sandybridge Other CPU"}), second)
    pq.write_table(pq.read_table(first).replace_schema_metadata(None), first)  # as stored before 2026-12-19
    assert kernels_tags(cfg, ["test"]) == {"vision_kernels.test": "openblas:Sandybridge Other CPU | unknown"}
    assert run_vision(cfg, "test", progress=False)[1].num_rows == 2  # both chunks still read


def test_the_kernels_name_an_openblas_override():
    """OPENBLAS_CORETYPE makes OpenBLAS use another family's kernels: the record says which, and why."""
    from tasks.runtime import blas_kernels
    blas, family = blas_kernels().split(" ", 1)[0].split(":")
    # on x86 a family other than this CPU's own that it can run; elsewhere its own, which still shows the
    # override recorded and obeyed
    want = "Sandybridge" if platform.machine() in ("x86_64", "AMD64") else family
    env = {**os.environ, "OPENBLAS_CORETYPE": want}
    out = subprocess.run([sys.executable, "-c", "from tasks.runtime import blas_kernels; print(blas_kernels())"],
                         env=env, capture_output=True, text=True, check=True, cwd=ROOT).stdout.strip()
    assert out.endswith(f" OPENBLAS_CORETYPE={want}"), out
    if blas == "openblas":  # numpy's wheels: the family it runs is the one asked for
        assert out.startswith(f"openblas:{want} "), out


def test_the_views_do_not_depend_on_what_the_posterior_digest_leaves_out(tmp_path):
    """The other direction of the digest's claim: under those stimulus-only settings the three fixed
    views come out byte-identical (only the stimulus image changes)."""
    from tasks.stimuli import VIEW_COLUMNS, dataset_specs, render_scenes
    cfg = config_from_argv([f"data_root={tmp_path}", *ARGS])
    other = config_from_argv([f"data_root={tmp_path}", *ARGS, "render.image_size=32", "render.fov_deg=30",
                              "render.roll_sd_deg=1", "render.cam_r_sd=0.1", "render.target_sd=0.1"])
    spec = dataset_specs(cfg)["test"]
    a, b = render_scenes(spec, 0, 3, cfg), render_scenes(spec, 0, 3, other)
    assert a.column("image_png") != b.column("image_png")
    for col in VIEW_COLUMNS:
        assert a.column(col).equals(b.column(col)), col


def test_unread_scenes_are_named_once(capsys):
    per_scene = pa.table({"scene_id": ["a", "b", "c"], "status": ["ok", "error", "ok"],
                          "error": ["", "scene b: view1_png is not a readable PNG", ""]})
    assert report_unread(per_scene, "transfer3") == ["b"]
    out = capsys.readouterr().out
    assert out.count("vision: 1 scene(s) of transfer3 could not be read") == 1 and "view1_png" in out
    assert report_unread(per_scene.slice(0, 1), "test") == [] and capsys.readouterr().out == ""
    # the same posterior read twice in one process (the paper flow's test set) is named once
    for _ in range(2):
        assert report_unread(per_scene, "test", posterior="test-posterior-1") == ["b"]
    assert capsys.readouterr().out.count("could not be read") == 1
    assert report_unread(per_scene, "test", posterior="test-posterior-2") == ["b"]
    assert capsys.readouterr().out.count("could not be read") == 1


def test_vision_accuracy_scores_counts_and_posterior_means():
    """Two scenes: one recovered with 2 cm and 4 cm errors on its upper blocks; one whose posterior
    mostly has a block too many (counted wrong; its few right-count samples still give its errors)."""
    truth = pa.table({"scene_id": ["a", "b"], "n_blocks": [3, 2],
                      "block_x": [[0.0, 0.1, 0.2], [0.0, 0.3]], "block_y": [[0.0, 0.0, 0.0], [0.0, 0.0]]})
    samples = pa.table({
        "scene_id": ["a", "a", "b", "b", "b"], "n_blocks": [3, 3, 3, 3, 2],
        "block_x": [[0, 0.11, 0.23], [0, 0.13, 0.25], [0, 0.3, 0.3], [0, 0.3, 0.3], [0, 0.3]],
        "block_y": [[0, 0, 0]] * 4 + [[0, 0.1]]})
    per_scene = pa.table({"scene_id": ["a", "b"], "status": ["ok", "ok"], "posterior_n_blocks": [3, 3]})
    v = vision_accuracy(samples, per_scene, truth)
    assert v["scenes"] == 2 and v["n_blocks_right"] == 0.5
    # errors: scene a 0.02 and 0.04 (x), scene b 0.1 (y): median 0.04
    assert v["median_error_m"] == pytest.approx(0.04)
