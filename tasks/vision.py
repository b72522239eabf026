"""The IPE's Bayesian vision on Ray: chains of a chunk of scenes run together, posterior to Parquet.

The vision runs once per scene and every (sigma, phi) cell of the physics sweep reuses it:
`run_vision` writes (or finds) data_root/vision/<dataset>/<digest>/chunk-<a>-<b>.{samples,scenes}.parquet, and
`physics_scenes` turns the samples into the sweep's input (physics.n_runs candidate towers per scene).

samples.parquet: scene_id, sample_index, n_blocks, block_x, block_y, log_likelihood (kept samples,
after burn-in, thinned). scenes.parquet: one row per scene: status ("ok" or "error"), error (the
message, naming the scene and the bad field), the MAP tower, posterior n, and per move type the
number of proposals and the acceptance rate (over every step, burn-in and tempered ones included).
A scene with a bad input (missing view, corrupt PNG, wrong size) gets its error row; the other scenes
of its chunk still run.
Scene s's chain draws from rng_for(seed, "ipe_vision", scene_id), and its likelihood is computed on
its own crop (ipe/vision.py), so its rows are the same whatever chunk, chunk size or data set size
it runs in (tested).
"""
from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import ray
from tqdm import tqdm

from conf import Config, ConfigError
from ipe.camera import fixed_views
from ipe.mh import MOVES
from ipe.render import decode_png
from ipe.seeding import rng_for
from ipe.vision import REVISION as VISION_REVISION
from ipe.vision import ObservationError, VisionParams, infer_towers, observation_from_rgb
from tasks import store
from tasks.runtime import blas_kernels, init_ray
from tasks import stimuli
from tasks.stimuli import VIEW_COLUMNS, camera_distribution

SEED_TAG = "ipe_vision"
SAMPLES_SCHEMA = pa.schema([
    ("scene_id", pa.string()), ("sample_index", pa.int32()), ("n_blocks", pa.int32()),
    ("block_x", pa.list_(pa.float64())), ("block_y", pa.list_(pa.float64())), ("log_likelihood", pa.float64()),
])
SCENES_SCHEMA = pa.schema(
    [("scene_id", pa.string()), ("status", pa.string()), ("error", pa.string()), ("n_samples", pa.int32()),
     ("posterior_n_blocks", pa.int32()), ("map_n_blocks", pa.int32()), ("map_block_x", pa.list_(pa.float64())),
     ("map_block_y", pa.list_(pa.float64())), ("map_log_posterior", pa.float64())]
    + [(f"proposed_{m}", pa.int64()) for m in MOVES] + [(f"accept_{m}", pa.float64()) for m in MOVES])


def vision_params(cfg: Config) -> VisionParams:
    v = cfg.vision
    return VisionParams(steps=v.steps, burn_in=v.burn_in, thin=v.thin, resolution=_resolution(cfg),
                        blur_sigma=v.blur_sigma, pixel_sd=v.pixel_sd, prior_sd=v.prior_sd,
                        min_blocks=v.min_blocks, max_blocks=v.max_blocks, anneal_steps=v.anneal_steps,
                        view_size=cfg.render.view_size, pool=_pool(cfg))


def _resolution(cfg: Config) -> int:
    size, res = cfg.render.view_size, cfg.vision.resolution or cfg.render.view_size
    if res < 8 or size % res:
        raise ConfigError(f"vision.resolution ({res}) must divide render.view_size ({size}) and be >= 8 (or 0: "
                          "the views' own size): the views are averaged over whole pixel blocks")
    return res


def _pool(cfg: Config) -> int:
    return cfg.render.view_size // _resolution(cfg)


def check_vision(cfg: Config, datasets=("test",), full_ipe: bool | None = None) -> None:
    """For parse_cli: the vision's settings, when the flow runs the full IPE (by default: when
    grid.models has ipe), and that its block counts admit every tower of `datasets`."""
    if not ("ipe" in cfg.grid.models if full_ipe is None else full_ipe):
        return
    vision_params(cfg)
    specs = stimuli.dataset_specs(cfg)
    v = cfg.vision
    for name in datasets:
        n = specs[name].n_blocks if name in specs else None
        if name != "train" and n is not None and not v.min_blocks <= n <= v.max_blocks:
            raise ConfigError(f"vision.min_blocks, vision.max_blocks: {v.min_blocks} to {v.max_blocks} blocks "
                              f"cannot infer {name}'s {n}-block towers; choose a range that holds {n}")


def vision_cameras(cfg: Config):
    """The same three fixed views the stimulus pipeline renders (its camera distribution's mean)."""
    return fixed_views(cfg.render.view_step_deg, camera_distribution(cfg))


def _observation(scene: dict, params: VisionParams) -> np.ndarray:
    sid = scene.get("scene_id", "?")
    views = []
    for col in VIEW_COLUMNS:
        data = scene.get(col)
        if data is None:
            raise ObservationError(f"scene {sid}: {col} is missing")
        try:
            views.append(decode_png(data))
        except Exception as e:  # PIL raises several types for a bad file
            # without object reprs (PIL's name the buffer's address): a rerun stores the same error row
            why = re.sub(r"<[^<>]* at 0x[0-9a-fA-F]+>", "in memory", str(e))
            raise ObservationError(f"scene {sid}: {col} is not a readable PNG ({type(e).__name__}: {why})") from None
    try:
        return observation_from_rgb(views, params.resolution, names=VIEW_COLUMNS, expected_size=params.view_size)
    except ObservationError as e:
        raise ObservationError(f"scene {sid}: {e}") from None


def infer_chunk(scenes: list[dict], params: VisionParams, cams, seed: int, block_size: float = 1.0):
    """Plain function (in-process or in a Ray task): (samples, scenes) tables for a chunk of scenes,
    each a dict with scene_id and the three view PNGs. Bad scenes get error rows, never an exception."""
    good, obs, errors = [], [], {}
    for scene in scenes:
        sid = str(scene.get("scene_id"))
        try:
            obs.append(_observation(scene, params))
            good.append(sid)
        except ObservationError as e:
            errors[sid] = str(e)
    samples = {name: [] for name in SAMPLES_SCHEMA.names}
    rows = {name: [] for name in SCENES_SCHEMA.names}
    result = None
    if good:
        rngs = [rng_for(seed, SEED_TAG, sid) for sid in good]
        result = infer_towers(np.stack(obs), cams, params, rngs, block_size=block_size)
        rates = result.acceptance_rates()
    index = {sid: c for c, sid in enumerate(good)}
    for scene in scenes:
        sid = str(scene.get("scene_id"))
        row = dict.fromkeys(SCENES_SCHEMA.names)
        row["scene_id"] = sid
        if sid in errors:
            row.update(status="error", error=errors[sid], n_samples=0)
        else:
            c = index[sid]
            ns = result.n[c]
            for j, k in enumerate(ns):
                samples["scene_id"].append(sid)
                samples["sample_index"].append(j)
                samples["n_blocks"].append(int(k))
                samples["block_x"].append(result.X[c, j, :k, 0].tolist())
                samples["block_y"].append(result.X[c, j, :k, 1].tolist())
                samples["log_likelihood"].append(float(result.log_likelihood[c, j]))
            mn = int(result.map_n[c])
            row.update(status="ok", error="", n_samples=len(ns), posterior_n_blocks=int(np.bincount(ns).argmax()),
                       map_n_blocks=mn, map_block_x=result.map_X[c, :mn, 0].tolist(),
                       map_block_y=result.map_X[c, :mn, 1].tolist(),
                       map_log_posterior=float(result.map_log_posterior[c]))
            for m, name in enumerate(MOVES):
                row[f"proposed_{name}"] = int(result.proposed[c, m])
                row[f"accept_{name}"] = None if np.isnan(rates[c, m]) else float(rates[c, m])
        for name in SCENES_SCHEMA.names:
            rows[name].append(row[name])
    # which kernels computed the chunk, in its scenes file's footer (kernels_tags): not a column, so chunks
    # stored before it was recorded still read, as 'unknown'
    per_scene = pa.table(rows, schema=SCENES_SCHEMA).replace_schema_metadata({KERNELS_KEY: blas_kernels()})
    return pa.table(samples, schema=SAMPLES_SCHEMA), per_scene


KERNELS_KEY = "physcene.kernels"

# deterministic per scene, so a retry after a dead worker returns the same rows
_infer_chunk_task = ray.remote(max_retries=3, num_returns=2)(infer_chunk)


def _chains_recipe(cfg: Config, name: str) -> dict:
    """What each scene's chain depends on: its three fixed views (not the stimulus image, which the vision
    never reads) and the vision's settings, but not how the set was cut into tasks and shards
    (vision.scenes_per_task, stimuli.chunk_size: a chain does not see its chunk-mates, tested), nor the
    set's size (scenes are seeded by index)."""
    spec = stimuli.dataset_specs(cfg)[name]
    vision = {k: v for k, v in dataclasses.asdict(cfg.vision).items() if k != "scenes_per_task"}
    vision["resolution"] = _resolution(cfg)  # 0 and the views' size are the same posterior
    return {"views": stimuli.views_recipe(cfg, spec), "vision": vision, "revision": VISION_REVISION}


def posterior_digest(cfg: Config, name: str) -> str:
    """The posterior of set `name` as a whole (its chains and its size): it names the full IPE's physics
    grids, so another chunking of the same posterior reuses them."""
    return store.recipe_digest({**_chains_recipe(cfg, name), "n_scenes": stimuli.dataset_specs(cfg)[name].n_scenes})


def vision_dir(cfg: Config, name: str) -> Path:
    """Where the chains of set `name` are stored, in chunk files chunk-<a>-<b> of scenes a..b-1: named by
    what a chain depends on only, so a run with another vision.scenes_per_task, or a larger set, reads
    what is there and infers only the scenes no chunk holds."""
    return Path(cfg.data_root) / "vision" / name / store.recipe_digest(_chains_recipe(cfg, name))


def _chunk_paths(folder: Path, a: int, b: int) -> tuple[Path, Path]:
    return folder / f"chunk-{a:07d}-{b:07d}.samples.parquet", folder / f"chunk-{a:07d}-{b:07d}.scenes.parquet"


CHUNK = re.compile(r"^chunk-(\d{7})-(\d{7})\.scenes\.parquet$")


def _stored_chunks(folder: Path) -> list[tuple[int, int]]:
    """The finished chunks (a, b) in the folder: those with a scenes file (written after its samples)."""
    found = [CHUNK.match(p.name) for p in folder.glob("chunk-*.scenes.parquet")] if folder.is_dir() else []
    return sorted(((int(m[1]), int(m[2])) for m in found if m), key=lambda ab: (ab[0], -ab[1]))


def _plan_chunks(n: int, stored, per_task: int) -> list[tuple[int, int]]:
    """Chunks of at most per_task scenes over the scenes 0..n-1 that no stored chunk holds."""
    covered = np.zeros(n, bool)
    for a, b in stored:
        covered[a:min(b, n)] = True
    out, i = [], 0
    while i < n:
        if covered[i]:
            i += 1
            continue
        j = i
        while j < n and not covered[j] and j - i < per_task:
            j += 1
        out.append((i, j))
        i = j
    return out


def run_vision(cfg: Config, name: str = "test", progress: bool = True) -> tuple[pa.Table, pa.Table]:
    """The posterior of every scene of a stimulus dataset: (samples, scenes), in scene order, computed once.

    Chunks of vision.scenes_per_task scenes (fewer, so that every CPU gets one) run as Ray tasks; the
    driver writes each chunk's pair of files as it returns (samples first, then scenes: an existing
    scenes file marks a whole chunk), so a killed run keeps its finished chunks and a rerun only infers
    the rest. Chunks of any earlier chunking count: each scene is read from the first stored chunk that
    holds it."""
    folder = vision_dir(cfg, name)
    store.remove_temporaries(folder)
    stimuli.ensure_dataset(cfg, name, progress=False)
    ids = stimuli.read_dataset(cfg, name, columns=["scene_id"]).column(0).to_pylist()
    stored = _stored_chunks(folder)
    missing = _plan_chunks(len(ids), stored, cfg.vision.scenes_per_task)
    if missing:
        params, cams = vision_params(cfg), vision_cameras(cfg)
        init_ray(cfg.ray)
        # at most an even share of the scenes per CPU: the laptop's 50 scenes were one 64-scene task on
        # one of its 2 cores (a chain's numbers do not depend on its chunk, so nothing else changes)
        share = -(-sum(b - a for a, b in missing) // max(1, int(ray.cluster_resources().get("CPU", 1))))
        missing = _plan_chunks(len(ids), stored, min(cfg.vision.scenes_per_task, share))
        table = stimuli.read_dataset(cfg, name, columns=["scene_id", *VIEW_COLUMNS])
        refs = {}
        for a, b in missing:
            s_ref, r_ref = _infer_chunk_task.remote(table.slice(a, b - a).to_pylist(), params, cams, cfg.seed,
                                                    cfg.world.block_size)
            refs[r_ref] = (s_ref, a, b)
        with tqdm(total=sum(b - a for a, b in missing), desc=f"vision {name}", unit="scene",
                  disable=not progress) as bar:
            todo = list(refs)
            while todo:
                done, todo = ray.wait(todo, num_returns=1)
                s_ref, a, b = refs[done[0]]
                samples_path, scenes_path = _chunk_paths(folder, a, b)
                store.write_parquet(ray.get(s_ref), samples_path)
                store.write_parquet(ray.get(done[0]), scenes_path)
                bar.update(b - a)
    samples, scenes = [], []
    for (a, b), mine in _chunks_read(folder, ids):
        keep = pa.array(mine)
        samples_path, scenes_path = _chunk_paths(folder, a, b)
        s = pq.read_table(samples_path, schema=SAMPLES_SCHEMA)
        r = pq.read_table(scenes_path, schema=SCENES_SCHEMA)
        samples.append(s.filter(pc.is_in(s.column("scene_id"), value_set=keep)))
        scenes.append(r.filter(pc.is_in(r.column("scene_id"), value_set=keep)))
    n_read = sum(s.num_rows for s in scenes)
    if n_read < len(ids):  # a chunk file vanished between the plan and the read (another process cleaning)
        raise RuntimeError(f"vision {name}: {len(ids) - n_read} scenes have no stored chunk in {folder}")
    return pa.concat_tables(samples), pa.concat_tables(scenes)


def _chunks_read(folder: Path, ids: list[str]):
    """((a, b), the scene ids read from it) for each stored chunk that run_vision reads: each scene from
    the first chunk (by start) that holds it."""
    taken = np.zeros(len(ids), bool)
    for a, b in _stored_chunks(folder):  # by start: the assigned ranges come out in scene order
        mine = [ids[i] for i in range(a, min(b, len(ids))) if not taken[i]]
        if mine:
            taken[a:b] = True
            yield (a, b), mine


def kernels_tags(cfg: Config, names) -> dict[str, str]:
    """{'vision_kernels.<set>': the kernels (tasks.runtime.blas_kernels) that computed the chunks of that
    set's posterior, ' | '-joined if more than one}, for a flow's MLflow run: a posterior resumed on a node
    of another CPU family shows two. 'unknown' for chunks stored before this was recorded."""
    out = {}
    for name in names:
        folder = vision_dir(cfg, name)
        ids = stimuli.read_dataset(cfg, name, columns=["scene_id"]).column(0).to_pylist()
        seen = set()
        for (a, b), _ in _chunks_read(folder, ids):
            meta = pq.read_schema(_chunk_paths(folder, a, b)[1]).metadata or {}
            seen.add(meta.get(KERNELS_KEY.encode(), b"unknown").decode())
        out[f"vision_kernels.{name}"] = " | ".join(sorted(seen))
    return out


_NAMED: set[str] = set()  # the posteriors (posterior_digest) whose unread scenes this process has named


def report_unread(per_scene: pa.Table, name: str, posterior: str | None = None) -> list[str]:
    """Prints the scenes of set `name` the vision could not read (they have no samples, so the full IPE
    leaves them out) and returns their ids. Printed once per `posterior` (its posterior_digest) in a
    process: the paper flow reads the test set's posterior for Experiment 1 and again for the tables."""
    failed = [r for r in per_scene.to_pylist() if r["status"] != "ok"]
    if failed and (posterior is None or posterior not in _NAMED):
        print(f"vision: {len(failed)} scene(s) of {name} could not be read and are left out of the full IPE: "
              + "; ".join(r["error"] for r in failed[:5]))
    if posterior is not None:
        _NAMED.add(posterior)
    return [r["scene_id"] for r in failed]


def inferred_scenes(cfg: Config, name: str):
    """The full IPE's input on set `name`: (scenes [(scene_id, towers)] for the physics, the digest of the
    posterior they come from, samples, per_scene); the scenes the vision could not read are named."""
    samples, per_scene = run_vision(cfg, name)
    digest = posterior_digest(cfg, name)
    report_unread(per_scene, name, posterior=digest)
    return physics_scenes(samples, cfg.physics.n_runs), digest, samples, per_scene


def physics_scenes(samples: pa.Table, n_per_scene: int = 20) -> list[tuple[str, list]]:
    """The physics sweep's input: per scene, n_per_scene posterior samples, evenly spaced through the
    chain (deterministic; samples are reused in order when a scene has fewer)."""
    d = samples.sort_by([("scene_id", "ascending"), ("sample_index", "ascending")]).to_pydict()
    by_scene: dict[str, list] = {}
    for sid, bx, by in zip(d["scene_id"], d["block_x"], d["block_y"]):
        by_scene.setdefault(sid, []).append((np.asarray(bx), np.asarray(by)))
    out = []
    for sid, towers in by_scene.items():
        S = len(towers)
        pick = [int((j + 0.5) * S / n_per_scene) for j in range(n_per_scene)] if S >= n_per_scene else \
            [j % S for j in range(n_per_scene)]
        out.append((sid, [towers[i] for i in pick]))
    return out


def vision_accuracy(samples: pa.Table, per_scene: pa.Table, truth: pa.Table) -> dict:
    """How well the posterior recovers the true towers: run_vision's (samples, per_scene) against the
    truth (scene_id, n_blocks, block_x, block_y).

    n_blocks_right: share of the inferred scenes whose posterior number of blocks (per_scene's
    posterior_n_blocks, the most frequent in the samples) is the true one.
    median_error_m, p90_error_m: horizontal distance between each block's posterior mean (over the
    samples with the true number of blocks) and its true position, over every block above the bottom
    one (which the model fixes at the origin) of every scene that has such samples."""
    d = samples.select(["scene_id", "n_blocks", "block_x", "block_y"]).to_pydict()
    by_scene: dict = {}
    for sid, k, bx, by in zip(d["scene_id"], d["n_blocks"], d["block_x"], d["block_y"]):
        by_scene.setdefault(sid, []).append((k, bx, by))
    inferred = {r["scene_id"]: r["posterior_n_blocks"] for r in per_scene.to_pylist() if r["status"] == "ok"}
    t = truth.select(["scene_id", "n_blocks", "block_x", "block_y"]).to_pydict()
    errors, right, scenes = [], 0, 0
    for sid, n, tx, ty in zip(t["scene_id"], t["n_blocks"], t["block_x"], t["block_y"]):
        if sid not in inferred:
            continue
        scenes += 1
        right += int(inferred[sid] == n)
        same = np.array([(bx, by) for k, bx, by in by_scene[sid] if k == n], float)  # (S, 2, n)
        if len(same) and n > 1:
            mean = same.mean(0)
            errors.extend(np.hypot(mean[0, 1:] - np.asarray(tx)[1:], mean[1, 1:] - np.asarray(ty)[1:]).tolist())
    return {"scenes": scenes, "n_blocks_right": right / scenes if scenes else float("nan"),
            "median_error_m": float(np.median(errors)) if errors else float("nan"),
            "p90_error_m": float(np.percentile(errors, 90)) if errors else float("nan")}
