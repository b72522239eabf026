"""Stimulus datasets in Parquet: rendering fanned out over Ray tasks, one shard per chunk of scenes.

Layout: DATA_ROOT/stimuli/<dataset>/_manifest.json and part-<start>-<stop>.parquet. The manifest holds
the digest of everything the pixels depend on (seed, world, rendering, chunking, the dataset's
spec); it is written before the first shard and marked complete after the last. A rerun with the
same digest reuses every shard already there (each shard is renamed into place only once whole), so
a killed run only renders what is missing; a different digest is refused, never mixed in.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import ray
from tqdm import tqdm

from conf import Config, ConfigError
from conf.config import RenderConf, WorldConf
from ipe.camera import RESTRICTED_RULE, CameraDistribution, fixed_views
from ipe.render import RENDERER_VERSION, TowerRenderer, encode_png
from ipe.scenes import DatasetSpec, experiment_specs, make_scene, reads_offset_sd4
from ipe.world import BARELY_UNSTABLE_RULE, BOUNDARY_RULE
from tasks import store

SCHEMA_VERSION = 1
CAMERA_COLUMNS = ("cam_r", "cam_theta", "cam_z", "cam_target_x", "cam_target_y", "cam_target_z",
                  "cam_roll_deg", "cam_fov_deg")
VIEW_COLUMNS = ("view0_png", "view1_png", "view2_png")
SCHEMA = pa.schema(
    [("scene_id", pa.string()), ("dataset", pa.string()), ("scene_index", pa.int32()), ("n_blocks", pa.int8()),
     ("block_x", pa.list_(pa.float64())), ("block_y", pa.list_(pa.float64())), ("stable", pa.bool_()),
     ("visual_instability", pa.float64())]
    + [(c, pa.float64()) for c in CAMERA_COLUMNS]
    + [("image_png", pa.binary())] + [(c, pa.binary()) for c in VIEW_COLUMNS])


class StaleDatasetError(ConfigError):
    """The folder holds a dataset made with another configuration."""


def dataset_specs(cfg: Config) -> dict[str, DatasetSpec]:
    s = cfg.stimuli
    return experiment_specs(s.n_test, s.n_train, s.n_boundary, s.n_transfer)


def camera_distribution(cfg: Config) -> CameraDistribution:
    r = cfg.render
    return CameraDistribution(r.cam_r_mean, r.cam_r_sd, r.cam_z_mean, r.cam_z_sd, r.target_sd, r.roll_sd_deg, r.fov_deg)


def dataset_dir(cfg: Config, name: str) -> Path:
    return Path(cfg.data_root) / "stimuli" / name


def tower_world(cfg: Config, offset_sd4: bool) -> dict:
    """The world's keys as a tower reads them: world.density (only the physics reads it) at its default,
    and world.offset_sd4 too unless the tower is drawn with it."""
    world = {**dataclasses.asdict(cfg.world), "density": WorldConf.density}
    return world if offset_sd4 else {**world, "offset_sd4": WorldConf.offset_sd4}


def towers_recipe(cfg: Config, spec: DatasetSpec) -> dict:
    """What a scene's tower and ground truth depend on (not how it is rendered: the camera has its own
    random stream); the number of scenes is left out, so a set can grow. The world's keys that the set's
    towers do not read are given at their defaults (so the folders, trainings and human designs of the
    defaults keep their names): world.density, which only the physics reads, and world.offset_sd4 where
    reads_offset_sd4 says no. Changing them refused the stimulus folders, and renamed every CNN training."""
    recipe = {"schema": SCHEMA_VERSION, "seed": cfg.seed, "world": tower_world(cfg, reads_offset_sd4(spec)),
              "spec": {k: v for k, v in dataclasses.asdict(spec).items() if k != "n_scenes"}}
    if spec.kind == "boundary":  # how its critical offsets are drawn
        recipe["boundary_rule"] = BOUNDARY_RULE
    if spec.kind == "barely_unstable":
        recipe["barely_unstable_rule"] = BARELY_UNSTABLE_RULE
    return recipe


# The render keys only the fixed views read: a stimulus image is the same whatever they are
VIEW_ONLY_KEYS = ("view_size", "view_step_deg")


def image_render(cfg: Config) -> dict:
    """The render keys as a stimulus image reads them: VIEW_ONLY_KEYS at their defaults."""
    return {**dataclasses.asdict(cfg.render), **{k: getattr(RenderConf, k) for k in VIEW_ONLY_KEYS}}


def pixels_recipe(cfg: Config, spec: DatasetSpec, images_only: bool = False) -> dict:
    """What the pixels of a scene depend on: its tower and the rendering; of a set without fixed views
    (or with images_only, the stimulus image alone, what CNNs and people see) not the views' settings,
    which are then given at their defaults (so the folders and trainings of the defaults keep their names)."""
    render = image_render(cfg) if images_only or not spec.with_views else dataclasses.asdict(cfg.render)
    recipe = {**towers_recipe(cfg, spec), "renderer": RENDERER_VERSION, "render": render}
    if spec.restricted_camera:
        recipe["restricted_rule"] = RESTRICTED_RULE
    return recipe


# What the IPE's three fixed views depend on besides the towers (fixed_views: the camera distribution's
# mean distance and height; the renderer's field): not the stimulus image's size or camera spread.
VIEW_RENDER_KEYS = ("view_size", "view_step_deg", "cam_r_mean", "cam_z_mean", "walls", "shadows")


def views_recipe(cfg: Config, spec: DatasetSpec) -> dict:
    """What the pixels of a scene's three fixed views depend on (the Bayesian vision's input)."""
    r = dataclasses.asdict(cfg.render)
    return {**towers_recipe(cfg, spec), "renderer": RENDERER_VERSION,
            "views": {k: r[k] for k in VIEW_RENDER_KEYS}}


def dataset_digest(cfg: Config, spec: DatasetSpec) -> str:
    """A dataset folder's identity: its pixels' recipe and its shard layout (stimuli.chunk_size)."""
    return store.recipe_digest({**pixels_recipe(cfg, spec), "chunk_size": cfg.stimuli.chunk_size})


def shard_ranges(n_scenes: int, chunk_size: int) -> list[tuple[int, int]]:
    return [(a, min(a + chunk_size, n_scenes)) for a in range(0, n_scenes, chunk_size)]


def shard_name(start: int, stop: int) -> str:
    return f"part-{start:07d}-{stop:07d}.parquet"


# ------------------------------------------------------------------ the work of one task

_RENDERERS: dict = {}


def _renderer(size: float, shadows: bool, walls: bool) -> TowerRenderer:
    """One pybullet client per worker process, made inside the task and kept for its later tasks."""
    key = (size, shadows, walls)
    if key not in _RENDERERS:
        _RENDERERS[key] = TowerRenderer(size, shadows, walls)
    return _RENDERERS[key]


def render_scenes(spec: DatasetSpec, start: int, stop: int, cfg: Config) -> pa.Table:
    """Scenes start..stop-1 of a dataset: geometry, ground truth, camera, the stimulus and (test sets)
    the IPE's three fixed views, as one Arrow table."""
    size, r = cfg.world.block_size, cfg.render
    renderer = _renderer(size, r.shadows, r.walls)
    cams = camera_distribution(cfg)
    views = fixed_views(r.view_step_deg, cams) if spec.with_views else []
    # All geometry first, then all pixels: interleaved, each render evicts the sampler's code and data
    # from the caches, and a scene cost 0.4 ms more to make (measured, benchmarks/bench_stimuli.py).
    scenes = [make_scene(spec, i, cfg.seed, cams, cfg.world.offset_sd4, size) for i in range(start, stop)]
    for scene in scenes:
        bx, by = scene["block_x"], scene["block_y"]
        scene["image_png"] = encode_png(renderer.render(bx, by, scene["camera"], r.image_size))
        for col, view in zip(VIEW_COLUMNS, views):
            scene[col] = encode_png(renderer.render(bx, by, view, r.view_size))
    # column-wise: Table.from_pylist cost 4 ms a scene
    return pa.table({name: [scene.get(name) for scene in scenes] for name in SCHEMA.names}, schema=SCHEMA)


def write_shard(spec: DatasetSpec, start: int, stop: int, cfg: Config) -> int:
    table = render_scenes(spec, start, stop, cfg)
    store.write_parquet(table, dataset_dir(cfg, spec.name) / shard_name(start, stop))
    return table.num_rows


# Worker death is retried by Ray; the shard is only renamed into place once written whole, and the
# same seeds give the same pixels, so a retry is harmless.
_write_shard_task = ray.remote(num_cpus=1, max_retries=3)(write_shard)


# ------------------------------------------------------------------ the driver side

def _plan(cfg: Config, names) -> list[tuple[DatasetSpec, dict, list]]:
    """Check every dataset's folder before any work: (spec, manifest, missing shard ranges)."""
    specs = dataset_specs(cfg)
    plans = []
    for name in names:
        if name not in specs:
            raise ConfigError(f"stimuli.datasets: {name!r} is not a dataset; choose from {', '.join(specs)}")
        spec, folder = specs[name], dataset_dir(cfg, name)
        digest = dataset_digest(cfg, spec)
        old = folder / "_manifest.json"
        if old.exists():
            made = store.read_json(old)
            found = made.get("digest")
            if found != digest:
                raise StaleDatasetError(
                    f"{folder} holds dataset {name!r} made with another configuration (digest {found}, this config "
                    f"gives {digest}{_differences(made, cfg)}); choose another data_root= or delete that folder")
        ranges = shard_ranges(spec.n_scenes, cfg.stimuli.chunk_size)
        missing = [(a, b) for a, b in ranges if not (folder / shard_name(a, b)).exists()]
        manifest = {"dataset": name, "digest": digest, "schema_version": SCHEMA_VERSION, "n_scenes": spec.n_scenes,
                    "spec": dataclasses.asdict(spec), "shards": [shard_name(a, b) for a, b in ranges],
                    "config": _manifest_config(cfg)}
        plans.append((spec, manifest, missing))
    return plans


def _manifest_config(cfg: Config) -> dict:
    """The settings a dataset folder's manifest records (its 'config')."""
    return {"seed": cfg.seed, "world": dataclasses.asdict(cfg.world), "render": dataclasses.asdict(cfg.render),
            "chunk_size": cfg.stimuli.chunk_size}


def _differences(manifest: dict, cfg: Config) -> str:
    """'; differs: key made -> now, ...' for the recorded settings that differ (a manifest's 'config')."""
    made = manifest.get("config") or {}
    out = []
    for key, value in _manifest_config(cfg).items():
        if isinstance(value, dict):
            out += [f"{key}.{k} {made[key][k]!r} -> {v!r}" for k, v in value.items()
                    if isinstance(made.get(key), dict) and k in made[key] and made[key][k] != v]
        elif key in made and made[key] != value:
            out.append(f"{'stimuli.' if key == 'chunk_size' else ''}{key} {made[key]!r} -> {value!r}")
    if not out and manifest.get("schema_version") != SCHEMA_VERSION:
        out.append(f"schema_version {manifest.get('schema_version')!r} -> {SCHEMA_VERSION!r}")
    return f"; differs: {', '.join(out)}" if out else "; the code's recipe changed (renderer or generator version)"


def check_stimulus_folders(cfg: Config, names) -> None:
    """For a flow's preflight: the named datasets exist in this config and their folders, where they
    exist, were made with it (a StaleDatasetError, a ConfigError, otherwise). Reads manifests only."""
    _plan(cfg, names)


def ensure_datasets(cfg: Config, names=None, progress: bool = True) -> dict[str, dict]:
    """Make (or reuse) the named datasets (default: cfg.stimuli.datasets); returns their manifests."""
    plans = _plan(cfg, names if names is not None else cfg.stimuli.datasets)
    pending = {}
    for spec, manifest, missing in plans:
        folder = dataset_dir(cfg, spec.name)
        if missing or not _is_complete(folder, manifest):
            folder.mkdir(parents=True, exist_ok=True)
            store.remove_temporaries(folder)
            store.write_json({**manifest, "complete": False}, folder / "_manifest.json")
        for a, b in missing:
            pending[_write_shard_task.remote(spec, a, b, cfg)] = b - a
    with tqdm(total=sum(pending.values()), desc="rendering stimuli", unit="scene", disable=not progress) as bar:
        todo = list(pending)
        while todo:
            done, todo = ray.wait(todo, num_returns=1)
            ray.get(done)  # re-raises a task's error here
            bar.update(pending[done[0]])
    out = {}
    for spec, manifest, _ in plans:
        folder = dataset_dir(cfg, spec.name)
        if not _is_complete(folder, manifest):
            store.write_json({**manifest, "complete": True}, folder / "_manifest.json")
        out[spec.name] = {**manifest, "complete": True}
    return out


def _is_complete(folder: Path, manifest: dict) -> bool:
    path = folder / "_manifest.json"
    if not path.exists():
        return False
    found = store.read_json(path)
    return bool(found.get("complete")) and found.get("shards") == manifest["shards"]


def ensure_dataset(cfg: Config, name: str, progress: bool = True) -> dict:
    return ensure_datasets(cfg, [name], progress)[name]


def dataset_files(cfg: Config, name: str) -> list[Path]:
    """The shard files of a complete dataset made with this config, in scene order."""
    specs = dataset_specs(cfg)
    if name not in specs:
        raise ConfigError(f"dataset: {name!r} is not a dataset; choose from {', '.join(specs)}")
    folder = dataset_dir(cfg, name)
    path = folder / "_manifest.json"
    if not path.exists():
        raise FileNotFoundError(f"no dataset {name!r} under {folder}: run flows/make_stimuli.py first")
    manifest = store.read_json(path)
    digest = dataset_digest(cfg, specs[name])
    if manifest.get("digest") != digest:
        raise StaleDatasetError(f"{folder} was made with another configuration (digest {manifest.get('digest')}, "
                                f"this config gives {digest})")
    wanted = [shard_name(a, b) for a, b in shard_ranges(specs[name].n_scenes, cfg.stimuli.chunk_size)]
    if not manifest.get("complete") or manifest.get("shards") != wanted:
        raise FileNotFoundError(f"dataset {name!r} under {folder} is incomplete for this config: run make_stimuli")
    return [folder / s for s in wanted]


def read_dataset(cfg: Config, name: str, columns=None) -> pa.Table:
    """The whole dataset as one table (columns=None: all). For the 200,000-image pool, stream the
    shards from `dataset_files` instead."""
    return pa.concat_tables([pq.read_table(p, columns=columns) for p in dataset_files(cfg, name)])


def dataset_fingerprint(cfg: Config, name: str) -> str:
    """Digest of a dataset's recipe, shard layout and size: what MLflow records about an input."""
    spec = dataset_specs(cfg)[name]
    return f"{dataset_digest(cfg, spec)}-{spec.n_scenes}"


def pixels_fingerprint(cfg: Config, name: str) -> str:
    """A set's stimulus images and size, whatever its shards and fixed views: what a CNN's training and
    evaluation read, and people see."""
    spec = dataset_specs(cfg)[name]
    return f"{store.recipe_digest(pixels_recipe(cfg, spec, images_only=True))}-{spec.n_scenes}"


def geometry_fingerprint(cfg: Config, name: str) -> str:
    """A set's towers and size, however rendered and sharded: the perfect-perception IPE's input."""
    spec = dataset_specs(cfg)[name]
    return f"{store.recipe_digest(towers_recipe(cfg, spec))}-{spec.n_scenes}"
