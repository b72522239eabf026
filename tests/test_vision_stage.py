"""The vision stage on real Ray: chunked, written as chunks return, resumed after a kill."""
from conf import config_from_argv
from tasks.vision import run_vision, vision_dir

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
