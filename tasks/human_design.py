"""The experiment's design, from the config: groups of test images, their catch trials, and the images.

Catch trials are dedicated scenes, not picked from the datasets: every test image must stay in the
groups to be judged, and the training pool's natural towers are rarely *clearly* stable or unstable
(and the paper-scale pool is 200,000 images to scan). Each catch tower is built to be unambiguous
(`tasks.human_protocol.catch_tower`), drawn from its own seeded stream, and rendered by the same
TowerRenderer with the same camera distribution as the stimuli; an unstable one is seen with its
overhang side-on (Experiment 3's restricted camera), so that it is visually apparent. They are cached
in DATA_ROOT/human/catch-<digest>.parquet (a few hundred images: seconds, in-process, no Ray).
"""
from __future__ import annotations

import sqlite3
from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from conf import Config, ConfigError
from ipe.camera import RESTRICTED_RULE, sample_camera
from ipe.render import TowerRenderer, encode_png
from ipe.seeding import rng_for
from ipe.world import visual_instability
from tasks import store
from tasks.human_protocol import CATCH_RULE, catch_plan, catch_tower, make_groups
from tasks.preflight import read_sqlite
from tasks.stimuli import (camera_distribution, dataset_fingerprint, image_render, pixels_fingerprint, read_dataset,
                           tower_world)

CATCH_SCHEMA = pa.schema([("scene_id", pa.string()), ("group", pa.int32()), ("n_blocks", pa.int8()),
                          ("block_x", pa.list_(pa.float64())), ("block_y", pa.list_(pa.float64())),
                          ("stable", pa.bool_()), ("visual_instability", pa.float64()), ("image_png", pa.binary())])


@dataclass(frozen=True)
class Design:
    scene_ids: tuple  # every test image, dataset by dataset, in scene order
    groups: tuple  # tuple of tuples of test scene ids
    catches: tuple  # per group, its catch ids (stable ones first)
    catch_stable: dict  # catch id -> True if stable
    digest: str  # what the groups, catch trials and images depend on: a database is bound to one design
    legacy_digest: str = ""  # the same design as digested before 2026-12 (with the stimuli's shard size)

    def trials(self, group: int) -> list[str]:
        return list(self.groups[group]) + list(self.catches[group])


def human_dir(cfg: Config) -> Path:
    return Path(cfg.data_root) / "human"


def db_path(cfg: Config) -> Path:
    return Path(cfg.human.db) if cfg.human.db else human_dir(cfg) / "responses.sqlite"


def another_design(path: Path, found: str, digest: str) -> str:
    return (f"human.db: {path} holds responses to another design (digest {found}, this config gives {digest}: "
            "other seed, human.datasets, group sizes or stimuli): give the config it was made with, or choose "
            "another human.db= or data_root=")


def check_database(cfg: Config) -> None:
    """For the flow's command line: an existing human.db is the experiment's, made for this design (read
    only, from the config alone), so that another design is refused before any stimulus is rendered, not
    after (the store checks it again when it opens)."""
    path = db_path(cfg)
    if not (path.is_file() and path.stat().st_size):
        return
    try:
        row = (read_sqlite(path, "SELECT value FROM meta WHERE key='design'") or [None])[0]
    except sqlite3.DatabaseError as e:
        if "no such table" not in str(e):  # locked, unreadable, damaged: not a question of whose database
            raise ConfigError(f"human.db: cannot read {path} ({e})") from None
        row = None  # no meta table: another program's database
    if row is None:
        raise ConfigError(f"human.db: {path} is a SQLite database but not the experiment's (it records no "
                          "design); give the database serve made (or a new path)")
    digest, legacy = design_digests(cfg)
    if row[0] not in (digest, legacy):
        raise ConfigError(another_design(path, row[0], digest))


def codes_path(cfg: Config) -> Path:
    """The completion codes' file, beside the database it comes from (it names platform ids: the operator's)."""
    db = db_path(cfg)
    return db.with_name(db.stem + ".codes.csv")


def check_datasets(cfg: Config) -> None:
    """For parse_cli (and build_design): the datasets participants see are test sets (a repeated one is
    already a config error)."""
    h = cfg.human
    if not h.datasets:
        raise ConfigError("human.datasets: name at least one dataset (e.g. [test])")
    if "train" in h.datasets:
        raise ConfigError("human.datasets: 'train' is the CNN training pool, not a test set; choose test sets")


def build_design(cfg: Config) -> Design:
    """Groups and catch ids from the config and the datasets' scene ids (no pixels read)."""
    check_datasets(cfg)
    scene_ids = []
    for name in cfg.human.datasets:
        scene_ids += read_dataset(cfg, name, ["scene_id"]).column("scene_id").to_pylist()
    groups = make_groups(scene_ids, cfg.human.group_size, cfg.seed)
    plan = catch_plan(len(groups), cfg.human.catch_per_kind)
    catches = tuple(tuple(cid for cid, g, _, _ in plan if g == gi) for gi in range(len(groups)))
    return Design(tuple(scene_ids), tuple(tuple(g) for g in groups), catches,
                  {cid: stable for cid, _, _, stable in plan}, *design_digests(cfg))


def design_digests(cfg: Config) -> tuple[str, str]:
    """(digest, legacy digest) of the design: the images shown and the scene ids, not how the stimuli are
    sharded (stimuli.chunk_size changes no image). Databases made before 2026-12-15 were bound to a
    digest with the shard layout (the legacy one): still accepted."""
    recipe = {"seed": cfg.seed, "group_size": cfg.human.group_size, "catch_per_kind": cfg.human.catch_per_kind,
              "datasets": {n: pixels_fingerprint(cfg, n) for n in cfg.human.datasets}}
    legacy = {**recipe, "datasets": {n: dataset_fingerprint(cfg, n) for n in cfg.human.datasets}}
    return store.recipe_digest(recipe), store.recipe_digest(legacy)


def catch_file(cfg: Config, design: Design) -> Path:
    """The catch images' cache, named by what they read: the design, the block size and the stimulus
    image's rendering. The keys they do not read (world.density and world.offset_sd4: catch towers are
    built, not drawn; the fixed views' render keys) are given at their defaults, so that changing them
    neither renders the catches again nor renames the defaults' file."""
    recipe = {"design": design.digest, "world": tower_world(cfg, offset_sd4=False), "render": image_render(cfg),
              "restricted_rule": RESTRICTED_RULE,  # an unstable catch is seen with the restricted camera
              "catch_rule": CATCH_RULE}
    digest = store.recipe_digest(recipe)
    return human_dir(cfg) / f"catch-{digest}.parquet"


def catch_camera(cfg: Config, g: int, k: int, stable: bool, bx, by, direction: float):
    """Group g's catch k is drawn from a stimulus camera; an unstable one's sees its overhang side-on."""
    return sample_camera(rng_for(cfg.seed, "human", "catch", g, k, "camera"), bx, by, camera_distribution(cfg),
                         cfg.world.block_size, facing_across=None if stable else direction)


def render_catches(cfg: Config, design: Design) -> pa.Table:
    size = cfg.world.block_size
    rows = []
    with TowerRenderer(size, cfg.render.shadows, cfg.render.walls) as renderer:
        for cid, g, k, stable in catch_plan(len(design.groups), cfg.human.catch_per_kind):
            bx, by, direction = catch_tower(cfg.seed, g, k, stable, size=size)
            cam = catch_camera(cfg, g, k, stable, bx, by, direction)
            rgb = renderer.render(bx, by, cam, cfg.render.image_size)
            rows.append({"scene_id": cid, "group": g, "n_blocks": len(bx), "block_x": bx.tolist(),
                         "block_y": by.tolist(), "stable": stable, "visual_instability": visual_instability(bx, by),
                         "image_png": encode_png(rgb)})
    return pa.Table.from_pylist(rows, schema=CATCH_SCHEMA)


def ensure_catches(cfg: Config, design: Design) -> Path:
    path = catch_file(cfg, design)
    if not path.exists():  # written whole or not at all (tasks.store), so an existing file is complete
        store.write_parquet(render_catches(cfg, design), path)
    return path


def load_images(cfg: Config, design: Design) -> dict[str, bytes]:
    """Every image the experiment shows, by scene or catch id: the server's in-memory index."""
    images = {}
    for name in cfg.human.datasets:
        t = read_dataset(cfg, name, ["scene_id", "image_png"])
        images.update(zip(t.column("scene_id").to_pylist(), t.column("image_png").to_pylist()))
    t = pq.read_table(ensure_catches(cfg, design), columns=["scene_id", "image_png"])
    images.update(zip(t.column("scene_id").to_pylist(), t.column("image_png").to_pylist()))
    missing = [s for g in range(len(design.groups)) for s in design.trials(g) if s not in images]
    if missing:
        raise ConfigError(f"{len(missing)} trial images are missing (first: {missing[0]}); rerun make_stimuli")
    return images
