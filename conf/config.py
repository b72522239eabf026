"""One typed, frozen configuration object, loaded from a YAML profile plus `key=value` overrides.

A flow is called as `python flows/X.py [profile=laptop] [data_root=DIR] [section.key=value ...]`.
Every key, its default and its meaning comes from the dataclasses below (`--help` prints them), and
every value is checked (type, range, allowed choices) before any work starts.
"""
from __future__ import annotations

import dataclasses
import difflib
import hashlib
import json
import math
import os
import re
import typing
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import urlparse

import yaml

CONF_DIR = Path(__file__).resolve().parent
PROFILES = ("laptop", "paper")
DATASET_NAMES = (
    "test", "train",
    "boundary_vi1", "boundary_vi2", "boundary_vi3", "boundary_vi4", "boundary_unstable",
    "transfer3", "transfer5",
)

# What the paper's participants judged: the test set (Experiments 1, 2), the boundary cases (Figure 6) and
# the 3- and 5-block sets (Table 3). Not the training pool, nor the barely unstable set (CNNs only).
HUMAN_DATASETS = ("test", "boundary_vi1", "boundary_vi2", "boundary_vi3", "boundary_vi4", "transfer3", "transfer5")


class ConfigError(ValueError):
    """A bad key or value; the message names the key and what is allowed."""


def _f(default, help, *, min=None, max=None, choices=None, min_exclusive=False, max_exclusive=False):
    meta = {"help": help, "min": min, "max": max, "choices": choices, "min_exclusive": min_exclusive,
            "max_exclusive": max_exclusive}
    if isinstance(default, (list, dict)):
        raise TypeError("use tuples for sequence defaults (frozen config)")
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class RayConf:
    address: str = _f("", "Ray cluster to join: '' starts a local Ray (or uses RAY_ADDRESS), 'auto' joins a running cluster")
    num_cpus: int = _f(0, "CPUs for a local Ray; 0 = all cores", min=0)


@dataclass(frozen=True)
class WorldConf:
    block_size: float = _f(1.0, "side of each cubic block, metres: the paper's 1 m, the only size supported (the "
                           "towers' offsets, the camera ranges and the boundary sets are in block units)",
                           choices=(1.0,))
    density: float = _f(500.0, "block density, kg/m^3", min=0.0, min_exclusive=True)
    offset_sd4: float = _f(0.29, "sd (m) of each block's horizontal offset from the block below, 4-block towers "
                           "(the paper's value); other tower sizes use the sd that makes half stable, computed",
                           min=0.0, min_exclusive=True)


@dataclass(frozen=True)
class RenderConf:
    image_size: int = _f(256, "stimulus image side, pixels", min=16, max=1024)
    view_size: int = _f(128, "side of the IPE's three fixed views, pixels", min=16, max=1024)
    fov_deg: float = _f(32.0, "vertical field of view of the camera, degrees", min=5.0, max=120.0)
    cam_r_mean: float = _f(11.0, "camera distance from the tower axis, mean (m)", min=0.0, min_exclusive=True)
    cam_r_sd: float = _f(0.3, "camera distance, sd (m)", min=0.0)
    cam_z_mean: float = _f(3.0, "camera height, mean (m)", min=0.0)
    cam_z_sd: float = _f(0.01, "camera height, sd (m)", min=0.0)
    target_sd: float = _f(0.2, "noise (sd, m, per axis) added to the tower centre the camera aims at", min=0.0)
    roll_sd_deg: float = _f(2.0, "camera roll about its line of sight, sd (degrees)", min=0.0)
    view_step_deg: float = _f(45.0, "angle between the IPE's three fixed viewpoints, degrees", min=0.0, max=120.0,
                              min_exclusive=True)
    walls: bool = _f(True, "the field's 4 m walls, as in the paper (painted, nearly free)")
    shadows: bool = _f(False, "render shadows (the field is then drawn, not painted: about 8x the rendering time)")


@dataclass(frozen=True)
class StimuliConf:
    datasets: tuple = _f(DATASET_NAMES, "datasets make_stimuli writes", choices=DATASET_NAMES)
    # upper bounds far past the paper's (50x its pool, 1,000x its test set): planning a set's shards of a
    # mistyped 1e12 took minutes and gigabytes before any message
    n_test: int = _f(1000, "Experiment 1 test set: 4-block towers, exactly half stable", min=2, max=1_000_000)
    n_train: int = _f(200_000, "training pool: 4-block towers, natural stable fraction", min=1, max=10_000_000)
    n_boundary: int = _f(100, "towers per boundary set (stable, visual instability 1..4; and barely unstable)",
                         min=1, max=1_000_000)
    n_transfer: int = _f(200, "towers per transfer set (3 and 5 blocks), exactly half stable", min=2,
                         max=1_000_000)
    chunk_size: int = _f(1000, "scenes per Ray task and per Parquet shard", min=1)


@dataclass(frozen=True)
class PhysicsConf:
    friction: float = _f(0.2, "friction coefficient of blocks and ground", min=0.0)
    restitution: float = _f(0.2, "bounce (restitution) coefficient", min=0.0, max=1.0)
    gravity: float = _f(9.81, "gravity, m/s^2 downwards", min=0.0)
    dt: float = _f(0.01, "simulation step, s", min=0.0, min_exclusive=True)
    duration: float = _f(2.0, "simulated time per run, s", min=0.0, min_exclusive=True)
    force_duration: float = _f(1.0, "the perturbation force acts during this first part of the run, s", min=0.0)
    force_hz: float = _f(50.0, "rate at which the force direction is redrawn, Hz", min=0.0, min_exclusive=True)
    force_scale: float = _f(461.0, "Newtons per unit of phi. 461 was fitted to Table 1 by flows/calibrate.py "
                            "(docs/calibration.md); 1 = the paper read literally (every grid shows both)",
                            min=0.0, min_exclusive=True)
    force_per_block: bool = _f(True, "scale the force by (number of blocks / 4) of the run's tower, in every "
                                "experiment (the paper states it for Experiment 4; four blocks: x1)")
    fall_threshold: float = _f(0.2, "a run is a fall if the top block's height changed by more than this, m", min=0.0)
    move_threshold: float = _f(0.1, "a block moved if its centre travelled more than this, m (graded response)", min=0.0)
    n_runs: int = _f(20, "noisy simulations per scene and (sigma, phi)", min=1)
    early_stop: bool = _f(True, "end a run once its fall is decided (the graded response may "
                           "differ from a full run's by a block: 1.2% of the benchmark's runs)")
    maximal_coordinates: bool = _f(True, "Bullet rigid bodies (like the paper's ODE), 1.6x cheaper a step; false = "
                                   "pybullet's default multibodies (see benchmarks/results/physics.json)")
    scenes_per_task: int = _f(25, "scenes per Ray task in the sigma x phi sweep (each task runs every cell)",
                              min=1)


@dataclass(frozen=True)
class GridConf:
    sigma: tuple = _f((0.0, 0.05, 0.1, 0.15, 0.2), "position noise levels sigma, m", min=0.0)
    phi: tuple = _f((0.0, 35.0, 40.0, 45.0, 50.0), "perturbation force levels phi (times physics.force_scale N)",
                    min=0.0)
    chosen_sigma: float = _f(0.1, "the paper's chosen sigma for Experiments 2-4", min=0.0)
    chosen_phi: float = _f(40.0, "the paper's chosen phi for Experiments 2-4", min=0.0)
    models: tuple = _f(("ipe", "ipe_perfect"), "IPE variants swept: ipe = Bayesian vision, ipe_perfect = true geometry",
                       choices=("ipe", "ipe_perfect"))
    forces: tuple = _f(("literal", "calibrated"), "readings of phi swept: literal = Newtons, calibrated = "
                       "x physics.force_scale (each reading is a whole grid of simulations)",
                       choices=("literal", "calibrated"))


@dataclass(frozen=True)
class VisionConf:
    steps: int = _f(5000, "Metropolis-Hastings steps per scene", min=1)
    burn_in: int = _f(1000, "steps discarded before samples are kept", min=0)
    thin: int = _f(50, "keep every thin-th sample after burn-in", min=1)
    resolution: int = _f(0, "working resolution of the block masks, pixels: 0 = render.view_size, the views' own "
                            "pixels; a divisor of it pools them (faster, but a 0/1 hypothesis against pooled "
                            "coverage puts blocks a few cm off, benchmarks/bench_vision.py)", min=0, max=1024)
    blur_sigma: float = _f(2.0, "width of the Gaussian blur on observed and rendered masks, pixels (the paper's 2 "
                                "on the observed views)", min=0.0)
    min_blocks: int = _f(2, "fewest blocks a hypothesis may have", min=1)
    max_blocks: int = _f(6, "most blocks a hypothesis may have (the fixed views frame towers of up to 6)",
                         min=1, max=6)
    pixel_sd: float = _f(0.05, "likelihood noise sd on blurred mask values (smaller: sharper posterior)",
                         min=0.0, min_exclusive=True)
    prior_sd: float = _f(0.3, "tower prior: sd (m) of each block's offset from the block below, per axis",
                         min=0.0, min_exclusive=True)
    anneal_steps: int = _f(500, "burn-in steps over which the likelihood is tempered from 0.05 to 1 "
                           "(helps the chain find the mode; samples are kept only after burn_in)", min=0)
    scenes_per_task: int = _f(64, "scenes per Ray task at most (fewer when that would leave a CPU idle); their "
                              "chains run together in one batch", min=1)


@dataclass(frozen=True)
class CnnConf:
    networks: tuple = _f(("lenet", "alexnet", "alexnet_pretrained"), "networks the data sweep trains",
                         choices=("lenet", "alexnet", "alexnet_pretrained"))
    sizes: tuple = _f((100, 200, 500, 1000, 2000, 5000, 10000, 20000, 200000),
                      "training-set sizes (Experiment 2); each <= stimuli.n_train", min=1)
    subsets: int = _f(5, "independently sampled training sets per size (one when the size is the whole pool)",
                      min=1)
    lenet_size: int = _f(64, "LeNet input side, pixels (stimuli are resized)", min=16, max=1024)
    alexnet_size: int = _f(224, "AlexNet input side, pixels", min=63, max=1024)
    batch_size: int = _f(64, "SGD minibatch size", min=1)
    epochs: int = _f(10, "passes over the training set (small sets get more, see min_steps)", min=1)
    min_steps: int = _f(2000, "fewest SGD steps any model gets: small sets take more epochs", min=0)
    lr_lenet: float = _f(0.01, "SGD learning rate, LeNet (the paper's)", min=0.0, min_exclusive=True)
    lr_alexnet: float = _f(0.2, "SGD learning rate, AlexNet from scratch (the paper's)", min=0.0,
                           min_exclusive=True)
    lr_finetune: float = _f(0.01, "SGD learning rate, fine-tuning pretrained AlexNet (the paper's)", min=0.0,
                            min_exclusive=True)
    momentum: float = _f(0.9, "SGD momentum (ours: the paper states only SGD and its learning rates; 1 would "
                         "never forget a gradient)", min=0.0, max=1.0, max_exclusive=True)
    weight_decay: float = _f(5e-4, "SGD weight decay (L2; ours, the paper states none)", min=0.0)
    lr_schedule: str = _f("constant", "learning rate after the warmup: constant (the paper states no schedule), "
                          "or a half cosine from the lr to 0 over the training", choices=("constant", "cosine"))
    warmup_steps: int = _f(500, "linear learning-rate warmup, steps (ours: keeps AlexNet's lr 0.2 from diverging)",
                           min=0)
    clip_norm: float = _f(5.0, "clip the gradient norm to this (ours; 0 = off)", min=0.0)
    augment: bool = _f(True, "random left-right mirroring of training images (stability is mirror-invariant; "
                         "ours, not the paper's)")
    pretrained_weights: str = _f("", "torchvision-format ImageNet AlexNet state dict (.pth); '' = pretrained "
                                 "rows not run")
    cache_mb: float = _f(1024.0, "a training set whose decoded pixels fit this keeps them between epochs; "
                         "larger ones are streamed from the shards", min=0.0)
    num_workers: int = _f(1, "Ray Train workers per training (data parallel)", min=1)
    cpus_per_worker: int = _f(1, "CPUs per Ray Train worker (its torch threads)", min=1)
    device: str = _f("auto", "auto = a GPU per worker when the Ray cluster has GPUs, else CPU",
                     choices=("auto", "cpu", "gpu"))
    checkpoint_steps: int = _f(500, "report a Ray Train checkpoint at the end of the first epoch after this many "
                               "SGD steps since the last one (and after the last epoch); 1 = every epoch", min=1)
    keep_checkpoints: bool = _f(False, "keep each training's Ray Train checkpoints after it is recorded")


@dataclass(frozen=True)
class TrackingConf:
    uri: str = _f("", "MLflow tracking URI: '' = MLFLOW_TRACKING_URI if set, else sqlite:///DATA_ROOT/mlflow.db")
    experiment: str = _f("", "MLflow experiment name: '' = the flow's name")
    scheduled: bool = _f(False, "mark the run as a scheduled rerun (tag 'trigger=scheduled', filterable in the UI)")


@dataclass(frozen=True)
class HumanConf:
    datasets: tuple = _f(HUMAN_DATASETS, "datasets whose images the behavioural experiment shows (the paper's "
                                         "humans judged Experiments 1, 3 and 4's sets)", choices=DATASET_NAMES)
    group_size: int = _f(10, "test images per group (the paper's 10); a remainder forms one smaller group", min=1)
    catch_per_kind: int = _f(2, "easy catch trials per group of each kind, stable and unstable (the paper's 2 + 2)",
                             min=1)
    responses_per_group: int = _f(80, "valid responses wanted per group (the paper's 80); full groups get no one",
                                  min=1)
    session_timeout_min: float = _f(60.0, "an unfinished session stops holding its group's place after this, min",
                                    min=0.0, min_exclusive=True)
    host: str = _f("127.0.0.1", "address the experiment server listens on (0.0.0.0: every interface)")
    port: int = _f(8016, "port of the experiment server", min=1, max=65535)
    admin_token: str = _f("", "token for /admin: '' = a random one, printed at startup")
    db: str = _f("", "SQLite file of every answer: '' = DATA_ROOT/human/responses.sqlite")
    responses: str = _f("", "the human-response CSV export writes and the analyses read: "
                            "'' = DATA_ROOT/human/human_responses.csv")


@dataclass(frozen=True)
class Config:
    profile: str = _f("laptop", "profile the defaults came from", choices=PROFILES)
    data_root: str = _f("data", "folder holding stimuli, predictions and reports")
    seed: int = _f(2016, "root seed: every random draw derives from it and stable identifiers", min=0)
    ray: RayConf = field(default_factory=RayConf, metadata={"help": "Ray"})
    world: WorldConf = field(default_factory=WorldConf, metadata={"help": "blocks world"})
    render: RenderConf = field(default_factory=RenderConf, metadata={"help": "rendering"})
    stimuli: StimuliConf = field(default_factory=StimuliConf, metadata={"help": "stimulus datasets"})
    physics: PhysicsConf = field(default_factory=PhysicsConf, metadata={"help": "IPE noisy simulation"})
    grid: GridConf = field(default_factory=GridConf, metadata={"help": "sigma x phi grid"})
    vision: VisionConf = field(default_factory=VisionConf, metadata={"help": "IPE Bayesian vision"})
    tracking: TrackingConf = field(default_factory=TrackingConf, metadata={"help": "MLflow tracking"})
    cnn: CnnConf = field(default_factory=CnnConf, metadata={"help": "CNNs"})
    human: HumanConf = field(default_factory=HumanConf, metadata={"help": "behavioural experiment"})

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def digest(self, *sections: str) -> str:
        """Short stable digest of the named sections; with none, the config digest: every setting but
        EXECUTION_KEYS. It names the report folders and finds "the previous run of the same config"."""
        d = self.to_dict()
        if sections:
            part = {k: d[k] for k in sections}
        else:
            part = {k: v for k, v in d.items() if k not in EXECUTION_KEYS}
            for key in EXECUTION_KEYS:
                section, _, leaf = key.partition(".")
                if leaf:
                    part[section] = {k: v for k, v in part[section].items() if k != leaf}
        return hashlib.sha256(json.dumps(part, sort_keys=True).encode()).hexdigest()[:12]


# Where and how a run executes, not what it computes: left out of the config digest, so a scheduled run,
# a run on a cluster or under another data root is compared with the same science run anywhere (a
# rerun whose results then differ is flagged). Each stage's files keep their own keys (tasks/).
EXECUTION_KEYS = ("profile", "data_root", "ray", "tracking", "stimuli.chunk_size", "physics.scenes_per_task",
                  "vision.scenes_per_task", "cnn.cache_mb", "cnn.checkpoint_steps", "cnn.keep_checkpoints",
                  "human.host", "human.port", "human.admin_token", "human.db", "human.responses")


# ---------------------------------------------------------------- loading and checking

def _hints(cls) -> dict:
    return typing.get_type_hints(cls)


# YAML 1.1 (PyYAML) reads 1e-3 and 2e5 as strings (it wants 1.0e-3): numbers in that form are numbers here
_SCIENTIFIC = re.compile(r"[+-]?(\d+\.?\d*|\.\d+)[eE][+-]?\d+")


class _Loader(yaml.SafeLoader):
    """PyYAML's YAML 1.1 without its octal and base-60 numbers: `vision.steps=0100` was 64 and
    `human.port=20:00:00` 72000. Such text stays text here, so a number key refuses it (_check_scalar)."""


_INT, _FLOAT = "tag:yaml.org,2002:int", "tag:yaml.org,2002:float"
_Loader.yaml_implicit_resolvers = {first: [(tag, rx) for tag, rx in resolvers if tag not in (_INT, _FLOAT)]
                                   for first, resolvers in yaml.SafeLoader.yaml_implicit_resolvers.items()}
_Loader.add_implicit_resolver(_INT, re.compile(r"^(?:[-+]?0b[0-1_]+|[-+]?(?:0|[1-9][0-9_]*)|[-+]?0x[0-9a-fA-F_]+)$"),
                              list("-+0123456789"))
_Loader.add_implicit_resolver(_FLOAT, re.compile(r"^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+][0-9]+)?"
                                                 r"|\.[0-9_]+(?:[eE][-+][0-9]+)?|[-+]?\.(?:inf|Inf|INF)"
                                                 r"|\.(?:nan|NaN|NAN))$"), list("-+0123456789."))
# what YAML 1.1 would have read as octal (a leading zero) or base 60 (a:b): named in the error
_OLD_NUMBER = re.compile(r"[-+]?(0[0-9_]+|[0-9][0-9_]*(:[0-5]?[0-9])+(\.[0-9_]*)?)")


def _yaml(text: str):
    return yaml.load(text, Loader=_Loader)


@dataclass(frozen=True)
class Typed:
    """A command-line value as YAML read it, with the text as typed: a string-valued key takes the text
    (`data_root=2016_01`, `human.admin_token=0x1F`, `data_root=on`, `data_root=~`, `data_root=run #3`,
    `tracking.experiment=a: b`, where YAML reads 201601, 31, True, None, 'run' and a mapping), any other
    the value. Quotes around the whole value are dropped."""
    value: object
    raw: str


@dataclass(frozen=True)
class Unreadable:
    """A command-line value YAML cannot read (`[::1]:6379`): a text key takes its text, any other stops."""
    problem: str


def _refuse_non_value(key: str, value) -> None:
    """What a key that holds a value cannot take: text YAML could not read, or sub-keys (key.sub=...)."""
    if isinstance(value, Unreadable):
        raise ConfigError(f"{key}: cannot read value ({value.problem})")
    if isinstance(value, dict):
        raise ConfigError(f"{key}: is a value, not a section (got {key}.{next(iter(value))}=...)")


def _check_scalar(key: str, value, typ, meta: dict):
    if isinstance(value, Typed):
        value = value.raw if typ is str else value.value
    _refuse_non_value(key, value)
    if typ is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true or false, got {value!r}")
        return value
    if typ in (int, float) and isinstance(value, str) and _SCIENTIFIC.fullmatch(value.strip()):
        value = float(value)
        if typ is int and value.is_integer():
            value = int(value)
    old = " (a leading zero or a:b is not a decimal number: write it in decimal digits)" \
        if isinstance(value, str) and _OLD_NUMBER.fullmatch(value.strip()) else ""
    if typ is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key}: expected an integer, got {value!r}{old}")
    elif typ is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key}: expected a number, got {value!r}{old}")
        if not math.isfinite(value):
            raise ConfigError(f"{key}: expected a finite number, got {value!r}")
        value = float(value)
    elif typ is str:
        if not isinstance(value, (str, int, float)) or isinstance(value, bool):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
        value = str(value)
    lo, hi = meta.get("min"), meta.get("max")
    lo_op = ">" if meta.get("min_exclusive") else ">="
    hi_op = "<" if meta.get("max_exclusive") else "<="
    if lo is not None and (value < lo or (meta.get("min_exclusive") and value == lo)):
        raise ConfigError(f"{key}: must be {lo_op} {lo}" + (f" and {hi_op} {hi}" if hi is not None else "")
                          + f", got {value!r}")
    if hi is not None and (value > hi or (meta.get("max_exclusive") and value == hi)):
        raise ConfigError(f"{key}: must be {hi_op} {hi}" + (f" and {lo_op} {lo}" if lo is not None else "")
                          + f", got {value!r}")
    choices = meta.get("choices")
    if choices is not None and value not in choices:
        raise ConfigError(f"{key}: {value!r} is not allowed; choose from {', '.join(map(str, choices))}")
    return value


def _element_type(default: tuple):
    if default and all(isinstance(v, str) for v in default):
        return str
    return float


def _build(cls, data: dict, prefix: str):
    if isinstance(data, Typed) and isinstance(data.value, dict):  # section={key: value} as YAML
        data = data.value
    if not isinstance(data, dict):
        shown = data.raw if isinstance(data, Typed) else data
        raise ConfigError(f"{prefix.rstrip('.') or 'config'}: is a section, not a value; give its keys as "
                          f"{prefix}KEY=VALUE (got {shown!r})")
    hints = _hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(f"unknown key {prefix}{unknown[0]}{_did_you_mean(cls, unknown[0], prefix)}; keys here: "
                          f"{', '.join(prefix + k for k in fields)}")
    kwargs = {}
    for name, value in data.items():
        f, typ, key = fields[name], hints[name], prefix + name
        if dataclasses.is_dataclass(typ):
            kwargs[name] = _build(typ, value, key + ".")
        elif typ is tuple:
            if isinstance(value, Typed) and isinstance(value.value, (list, Unreadable)):
                value = value.value  # a list is its items, whatever the key's type
            _refuse_non_value(key, value)
            if not isinstance(value, (list, tuple)):
                value = [value]
            elem = _element_type(f.default)
            items = tuple(_check_scalar(f"{key}[{i}]", v, elem, f.metadata) for i, v in enumerate(value))
            repeated = sorted({v for v in items if items.count(v) > 1}, key=str)
            if repeated:  # a repeated cell, network or dataset would be computed twice and counted twice
                raise ConfigError(f"{key}: {repeated[0]!r} is listed twice; list each value once")
            kwargs[name] = items
        else:
            kwargs[name] = _check_scalar(key, value, typ, f.metadata)
    return cls(**kwargs)


def _did_you_mean(cls, name: str, prefix: str) -> str:
    """' (did you mean X?)': a close spelling here, or the same name in a section below (n_runs ->
    physics.n_runs), or a close section name at the top (gird.sigma -> grid)."""
    here = [f.name for f in dataclasses.fields(cls)]
    close = difflib.get_close_matches(name, here, n=1, cutoff=0.75)
    if close:
        return f" (did you mean {prefix}{close[0]}?)"
    hints = _hints(cls)
    below = [f"{prefix}{f}.{name}" for f in here if dataclasses.is_dataclass(hints[f])
             and name in {g.name for g in dataclasses.fields(hints[f])}]
    return f" (did you mean {below[0]}?)" if below else ""


def _merge(base: dict, extra: dict) -> dict:
    out = dict(base)
    for k, v in extra.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


# the spellings the project's issues use for two keys: `python flows/grid_sweep.py ray_address=auto`
ALIASES = {"ray_address": "ray.address", "tracking_uri": "tracking.uri"}


def parse_overrides(args: list[str]) -> dict:
    """`a.b=1 c=[x,y]` -> nested dict; values are read as YAML scalars or flow lists."""
    tree: dict = {}
    for arg in args:
        if "=" not in arg:
            raise ConfigError(f"argument {arg!r}: expected key=value (see --help)")
        key, raw = arg.split("=", 1)
        key = ALIASES.get(key, key)
        if not key:
            raise ConfigError(f"argument {arg!r}: empty key")
        try:
            value = _yaml(raw) if raw != "" else ""
        except yaml.YAMLError as e:  # an error for every key but a text one, which takes the text
            value = Unreadable(f"{raw!r}: {e.problem}")
        text = raw.strip()  # a text key takes the text as typed (see Typed), even `a: b` or `[::1]:6379`
        quoted = isinstance(value, str) and len(text) >= 2 and text[0] == text[-1] and text[0] in "'\""
        value = Typed(value, value if quoted else text)
        node = tree
        *parents, leaf = key.split(".")
        for p in parents:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ConfigError(f"{key}: {p} is a value, not a section")
        node[leaf] = value
    return tree


# MLflow 3's tracking stores by URI scheme ('' is a local folder); a dialect as in postgresql+psycopg2 counts
# as its database
TRACKING_SCHEMES = ("", "file", "sqlite", "postgresql", "mysql", "mssql", "http", "https", "databricks",
                    "databricks-uc", "uc")


# what ray.init takes: 'auto', host:port ([v6 address]:port), or a Ray Client ray://host:port
_RAY_ADDRESS = re.compile(r"(ray://)?(\[[0-9A-Fa-f:.]+\]|[^\s:/\[\]]+):\d{1,5}")


def check_ray_address(address: str, key: str = "ray.address") -> None:
    if address and address != "auto" and not _RAY_ADDRESS.fullmatch(address):
        raise ConfigError(f"{key}: {address!r} is not a Ray address; give auto, HOST:PORT or ray://HOST:PORT "
                          "('' starts a local Ray)")


def _validate(cfg: Config) -> Config:
    if not cfg.data_root.strip():  # '' would be the current folder: stimuli and mlflow.db in the checkout
        raise ConfigError("data_root: give a folder (the default is 'data', under the current folder)")
    check_ray_address(cfg.ray.address)
    scheme = urlparse(cfg.tracking.uri).scheme.split("+")[0]
    if cfg.tracking.uri and scheme not in TRACKING_SCHEMES:
        raise ConfigError(f"tracking.uri: scheme {scheme!r} of {cfg.tracking.uri!r} is not an MLflow store; choose "
                          f"from {', '.join(s + '://' for s in TRACKING_SCHEMES if s)} ('' = "
                          "sqlite:///DATA_ROOT/mlflow.db; a folder needs MLFLOW_ALLOW_FILE_STORE=true)")
    v = cfg.vision
    if v.min_blocks > v.max_blocks:
        raise ConfigError(f"vision.min_blocks ({v.min_blocks}) must be <= vision.max_blocks ({v.max_blocks})")
    if v.burn_in >= v.steps:
        raise ConfigError(f"vision.burn_in ({v.burn_in}) must be < vision.steps ({v.steps})")
    if v.anneal_steps > v.burn_in:
        raise ConfigError(f"vision.anneal_steps ({v.anneal_steps}) must be <= vision.burn_in ({v.burn_in}): "
                          "the tempered steps are not posterior samples")
    ph = cfg.physics
    if ph.force_duration > ph.duration:
        raise ConfigError("physics.force_duration must be <= physics.duration")
    for name in ("duration", "force_duration"):  # a run is a whole number of steps, as the paper's 200 of 10 ms
        steps = getattr(ph, name) / ph.dt
        if abs(steps - round(steps)) > 1e-6:
            raise ConfigError(f"physics.{name} ({getattr(ph, name):g} s) must be a whole number of physics.dt "
                              f"({ph.dt:g} s) steps, got {steps:g}")
    if ph.dt > 1.0 / ph.force_hz + 1e-12:
        raise ConfigError(f"physics.dt ({ph.dt:g} s) must be <= 1 / physics.force_hz ({1 / ph.force_hz:g} s): "
                          "the force's direction is redrawn at most once a step")
    for axis in ("sigma", "phi"):  # cell files are named by %g of each value (6 significant digits): a
        # finer value would reuse the file of another, seeded otherwise (the chosen cell's too)
        for key, xs in ((f"grid.{axis}", getattr(cfg.grid, axis)), (f"grid.chosen_{axis}", [getattr(cfg.grid, f"chosen_{axis}")])):
            for x in xs:
                if float(f"{x:g}") != x:
                    raise ConfigError(f"{key}: {x!r} has more than 6 significant digits, which name its cell "
                                      f"({x:g}); give at most 6")
    for section, name in (("grid", "sigma"), ("grid", "phi"), ("grid", "models"), ("grid", "forces"),
                          ("stimuli", "datasets"), ("cnn", "networks"), ("cnn", "sizes")):
        if not getattr(getattr(cfg, section), name):
            f = next(f for f in dataclasses.fields(getattr(cfg, section)) if f.name == name)
            choices = f.metadata.get("choices")
            raise ConfigError(f"{section}.{name}: give at least one value"
                              + (f" (choose from {', '.join(choices)})" if choices else ""))
    if cfg.stimuli.n_test % 2 or cfg.stimuli.n_transfer % 2:
        raise ConfigError("stimuli.n_test and stimuli.n_transfer must be even (test sets are exactly balanced)")
    return cfg


def load_config(profile: str = "laptop", overrides: dict | list[str] | None = None) -> Config:
    """The profile's YAML merged with overrides (a nested dict or `key=value` strings), checked."""
    if profile not in PROFILES:
        raise ConfigError(f"profile: {profile!r} is not a profile; choose from {', '.join(PROFILES)}")
    data = _yaml((CONF_DIR / f"{profile}.yaml").read_text()) or {}
    if isinstance(overrides, list):
        overrides = parse_overrides(overrides)
    data = _merge(data, overrides or {})
    data["profile"] = profile
    return _validate(_build(Config, data, ""))


def config_from_argv(argv: list[str]) -> Config:
    """Reads `profile=` first (it picks the defaults), then applies every other override. data_root is made
    absolute here, against the caller's folder: Ray workers, on a cluster too, start in folders of their
    own, and would otherwise write a relative data root somewhere else."""
    tree = parse_overrides(argv)
    profile = tree.pop("profile", "laptop")
    profile = profile.raw if isinstance(profile, Typed) else profile
    cfg = load_config(str(profile), tree)
    return dataclasses.replace(cfg, data_root=os.path.abspath(os.path.expanduser(cfg.data_root)))


def help_text(profile: str = "laptop") -> str:
    cfg = load_config(profile)
    lines = [f"keys (defaults from profile={profile}; override with key=value, lists as [a,b]):"]

    def walk(obj, prefix):
        for f in dataclasses.fields(obj):
            value = getattr(obj, f.name)
            if dataclasses.is_dataclass(value):
                lines.append(f"  [{prefix}{f.name}] {f.metadata.get('help', '')}")
                walk(value, prefix + f.name + ".")
            else:
                shown = json.dumps(list(value) if isinstance(value, tuple) else value)
                extra = f" (one of: {', '.join(map(str, f.metadata['choices']))})" if f.metadata.get("choices") else ""
                lines.append(f"  {prefix}{f.name} = {shown}\n      {f.metadata.get('help', '')}{extra}")

    walk(cfg, "")
    lines.append("aliases: " + ", ".join(f"{a}= is {k}=" for a, k in ALIASES.items()))
    return "\n".join(lines)
