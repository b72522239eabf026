"""Every configuration key: its section, type, default, range and meaning, as frozen dataclasses.

conf/config.py reads a YAML profile and `key=value` overrides into them and checks the values;
`--help` prints what is here.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

CONF_DIR = Path(__file__).resolve().parent
PROFILES = ("laptop", "paper")
DATASET_NAMES = (
    "test", "train",
    "boundary_vi1", "boundary_vi2", "boundary_vi3", "boundary_vi4", "boundary_unstable",
    "transfer3", "transfer4", "transfer5",
)

# What the paper's participants judged: the test set (Experiments 1, 2), the boundary cases (Figure 6) and
# the 3-, 4- and 5-block sets (Table 3). Not the training pool, nor the barely unstable set (CNNs only).
HUMAN_DATASETS = ("test", "boundary_vi1", "boundary_vi2", "boundary_vi3", "boundary_vi4", "transfer3", "transfer4",
                  "transfer5")


class ConfigError(ValueError):
    """A bad key or value; the message names the key and what is allowed."""


def _f(default, help, *, min=None, max=None, choices=None, min_exclusive=False, max_exclusive=False, whole=False):
    """A key: its default, help and checks. whole: every number must be a whole number (kept as the type
    the key has, so digests of configs stay as they were)."""
    meta = {"help": help, "min": min, "max": max, "choices": choices, "min_exclusive": min_exclusive,
            "max_exclusive": max_exclusive, "whole": whole}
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
    n_transfer: int = _f(200, "towers per transfer set (3, 4 and 5 blocks), exactly half stable", min=2,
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
                      "training-set sizes (Experiment 2); each <= stimuli.n_train", min=1, whole=True)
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
    group_size: int = _f(10, "images per group, from the sets of human.datasets (the paper's 10); a remainder "
                            "forms one smaller group", min=1)
    catch_per_kind: int = _f(2, "easy catch trials per group of each kind, stable and unstable (the paper's 2 + 2)",
                             min=1)
    responses_per_group: int = _f(80, "valid responses wanted per group (the paper's 80); full groups get no one",
                                  min=1)
    session_timeout_min: float = _f(60.0, "an unfinished session stops holding its group's place after this, min "
                                    "(one with no answer yet after 10 min at most)",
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

    def digest(self, *sections: str, unread: tuple = (), base: "Config | None" = None) -> str:
        """Short stable digest of the named sections; with none, the config digest: every setting but
        EXECUTION_KEYS. It names the report folders and finds "the previous run of the same config".
        unread: sections or section.key a flow does not read, given at base's values (its profile's
        defaults), so that changing them neither renames its reports nor ends the comparison of reruns."""
        d = self.to_dict()
        if unread:
            b = base.to_dict()
            for key in unread:
                section, _, leaf = key.partition(".")
                if leaf:
                    d[section] = {**d[section], leaf: b[section][leaf]}
                else:
                    d[section] = b[section]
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
