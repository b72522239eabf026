"""The IPE's physical inference: noisy pybullet simulations of a tower, and the probability it falls.

As the paper states it (section "The Intuitive Physics Engine Model"): friction 0.2, bounce 0.2, 1 m
cubes of density 500 kg/m^3, gravity 9.81 m/s^2 down, 10 ms steps for 2 s. Before each run, Gaussian
noise (sd sigma) is added to every block's horizontal position; during the first second a horizontal
force of magnitude phi (times `force_scale` N, see flows/calibrate.py) acts at the centre of the bottom
face of the bottom block, its direction drawn uniformly from (0, 2 pi) and redrawn at 50 Hz. A run is a
fall if the top block's height changed by more than 0.2 m at the end.

Speed (benchmarks/bench_physics.py): one pybullet client per process; a fresh world (resetSimulation,
ground, cube shape: ~1.8 ms) once per call of simulate_falls, so that a call's numbers never depend on
what ran before it (see _World); within a call, bodies removed and recreated per run; and an early stop
once the outcome is settled, and only after the force period (or under a force too weak to slide the
bottom block, see PhysicsParams.holding_force): every block at rest in a stack that stands by the
centre-of-mass rule; or the top block clearly fallen and every block either moved for good or at rest
(see _check). These two levers change no fall outcome in the benchmark's runs (against full runs from a
fresh world; before the stack had to stand, about 1 run in 2,400 tipping slowly from rest was stopped).
The graded response can still differ in about 1% of runs, by a block: one at rest when the run stops
may be hit later by a tumbling one (the benchmark measures it; physics.early_stop=false runs every
step).
Maximal coordinates (Bullet's rigid bodies, the model of the paper's ODE) cost 1.6x less a step;
they agree with pybullet's default multibodies unforced and under weak forces, but not run for run
under forces that shove the tower around (the benchmark reports both; physics.maximal_coordinates
chooses). Solver settings are pybullet's defaults (at most 50 iterations a step, fewer once the
residual is below 1e-7): fewer iterations, or a looser residual, change outcomes
(benchmarks/solver_tolerance.py).

Plain numpy in, numpy out: no Ray, MLflow or config imports (tasks/physics.py builds the params).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

from ipe.engine import pb
from ipe.seeding import rng_for
from ipe.world import is_stable

# A resting tower in Bullet creeps at ~2-3 mm/s (contact jitter), so "at rest" is "every block slower
# than REST_SPEED (m/s and rad/s) at REST_CHECKS consecutive checks", not "velocities ~0". Every tower
# starts at rest, and one past its tipping point starts to tip slowly: at rest counts only for a stack
# that stands (see _stands).
REST_SPEED = 1e-2
REST_CHECKS = 3
CHECK_SECONDS = 0.02  # between early-stop checks (2 steps at the paper's dt), whatever physics.dt is
UPRIGHT_COS = math.cos(math.radians(2.0))  # a block tilted less than this is lying flat on the one below
LEVEL_TOLERANCE = 0.05  # m: a block within this of its level's height is still on the block below
# Bumped whenever a change can alter any simulated number, so stored predictions are not reused across it
# (2: a fresh world per call of simulate_falls, see _World; 3: runs with identical inputs simulated once,
# d0b80ee, which changed the sigma = 0 cells after 2 was set and did not bump it; 4: at rest stops a run
# only for a standing stack, and the checks are timed in seconds: before, a tower tipping slowly from
# rest could be stopped as standing, about 1 run in 2,400 at the paper's dt, and most at a finer one;
# 5: no early stop while the force can slide the bottom block, and a block counts as moved only for good:
# before, a fallen run was stopped with a block the force, or its own slide, then took back inside
# move_threshold, about 1 forced run in 200 under the calibrated force).
REVISION = 5


@dataclass(frozen=True)
class PhysicsParams:
    """Plain values of the simulation (built from conf PhysicsConf + WorldConf by tasks/physics.py)."""
    friction: float = 0.2
    restitution: float = 0.2
    gravity: float = 9.81
    dt: float = 0.01
    duration: float = 2.0
    force_duration: float = 1.0
    force_hz: float = 50.0
    force_scale: float = 1.0
    force_per_block: bool = True
    fall_threshold: float = 0.2
    move_threshold: float = 0.1
    block_size: float = 1.0
    density: float = 500.0
    early_stop: bool = True
    maximal_coordinates: bool = True  # btRigidBody (as ODE, the paper's engine); False: btMultiBody, pybullet's default

    def __post_init__(self):
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, float) and not math.isfinite(value):
                raise ValueError(f"physics.{f.name}: must be a finite number, got {value!r}")
        for name in ("dt", "duration", "force_hz", "block_size", "density"):
            if not getattr(self, name) > 0:
                raise ValueError(f"physics.{name}: must be > 0, got {getattr(self, name)!r}")
        for name in ("friction", "gravity", "force_duration", "force_scale", "fall_threshold", "move_threshold"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"physics.{name}: must be >= 0, got {getattr(self, name)!r}")
        if not 0 <= self.restitution <= 1:
            raise ValueError(f"physics.restitution: must be in [0, 1], got {self.restitution!r}")
        if self.force_duration > self.duration:
            raise ValueError("physics.force_duration: must be <= physics.duration")

    @classmethod
    def from_values(cls, **values) -> "PhysicsParams":
        """Keeps only the keys this class knows (so a whole config section's dict can be passed)."""
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in values.items() if k in names})

    @property
    def n_steps(self) -> int:
        return int(round(self.duration / self.dt))

    @property
    def n_force_steps(self) -> int:
        return int(round(self.force_duration / self.dt))

    def holding_force(self) -> float:
        """A force below this cannot slide a resting bottom block, even with nothing on it: half its
        static friction limit (mu m g). The force acts at the bottom face, so it has no tipping moment:
        once such a tower is at rest, the rest of the force period changes nothing (the literal
        reading's 35-50 N is far below: 0.5 x 0.2 x 500 kg x 9.81 = 490 N)."""
        return 0.5 * self.friction * self.density * self.block_size ** 3 * self.gravity

    def force_newtons(self, phi: float, n_blocks: int) -> float:
        """phi * force_scale N; with force_per_block (every experiment) times n_blocks / 4 of the run's tower."""
        scale = n_blocks / 4.0 if self.force_per_block else 1.0
        return phi * self.force_scale * scale


# ------------------------------------------------------------------ random draws of one run

def _run_draws(rng: np.random.Generator, n_blocks: int, sigma: float, params: PhysicsParams):
    """Noise first, then directions: a fixed order, so a run's draws depend only on its seed."""
    noise = rng.normal(0.0, 1.0, size=(n_blocks, 2)) * sigma
    n_dirs = max(1, int(math.ceil(params.force_duration * params.force_hz - 1e-9)))
    angles = rng.uniform(0.0, 2.0 * np.pi, size=n_dirs)
    return noise, angles


def _direction_index(step: int, params: PhysicsParams) -> int:
    # Which 1/force_hz interval step k's start time falls in (1e-9 guards 0.02 * 50 = 0.99999...).
    return int(math.floor(step * params.dt * params.force_hz + 1e-9))


# ------------------------------------------------------------------ the per-process pybullet world

class _World:
    """One DIRECT client per process. reset() gives a fresh world (ground plane, cube shape); runs then
    remove and recreate only the tower's bodies.

    Why a reset per call of simulate_falls: a world's history leaks into later runs. After other runs in
    the same world, 1-3% of full 200-step runs ended a few micrometres from where the same run ends in a
    fresh world (measured; not the body ids' order; Bullet's broadphase keeps state across runs), which
    chaos can grow into a different outcome. A call's runs always go in the same order from a fresh
    world, so its result depends on its inputs only: on any worker, after a retry, in any order."""

    def __init__(self):
        self.client = pb.connect(pb.DIRECT)
        self.bodies: list[int] = []

    def reset(self, params: PhysicsParams):
        c = self.client
        pb.resetSimulation(physicsClientId=c)
        pb.setGravity(0, 0, -params.gravity, physicsClientId=c)
        pb.setTimeStep(params.dt, physicsClientId=c)
        self.plane = pb.createMultiBody(0, pb.createCollisionShape(pb.GEOM_PLANE, physicsClientId=c),
                                        physicsClientId=c)
        f, r = _per_body(params.friction), _per_body(params.restitution)
        pb.changeDynamics(self.plane, -1, lateralFriction=f, restitution=r, physicsClientId=c)
        self._cubes: dict[float, int] = {}
        self.bodies = []

    def cube(self, size: float) -> int:
        if size not in self._cubes:
            self._cubes[size] = pb.createCollisionShape(
                pb.GEOM_BOX, halfExtents=[size / 2] * 3, physicsClientId=self.client)
        return self._cubes[size]

    def place(self, xyz: np.ndarray, params: PhysicsParams) -> list[int]:
        c = self.client
        for b in self.bodies:
            pb.removeBody(b, physicsClientId=c)
        shape = self.cube(params.block_size)
        mass = params.density * params.block_size ** 3
        f, r = _per_body(params.friction), _per_body(params.restitution)
        # one createMultiBody per block (~190 us each): batchPositions is ~4x cheaper a body, but once
        # removed bodies' ids are reused it returns wrong ids, and even in a fresh world pybullet's client
        # then miscounts the bodies (pybullet 3.2.7, measured), so it is not used
        self.bodies = []
        for p in xyz:
            b = pb.createMultiBody(mass, shape, basePosition=p.tolist(),
                                   useMaximalCoordinates=params.maximal_coordinates, physicsClientId=c)
            pb.changeDynamics(b, -1, lateralFriction=f, restitution=r, physicsClientId=c)
            self.bodies.append(b)
        return self.bodies


def _per_body(coefficient: float) -> float:
    """Bullet combines two bodies' friction (and restitution) by multiplying them; giving every body
    sqrt(c) makes every contact (block-block and block-ground) have the paper's c."""
    return math.sqrt(coefficient)


_WORLD: _World | None = None


def _world() -> _World:
    global _WORLD
    if _WORLD is None or not pb.isConnected(_WORLD.client):
        _WORLD = _World()
    return _WORLD


# ------------------------------------------------------------------ simulation

def start_positions(block_x, block_y, size: float) -> np.ndarray:
    """Block centres (n, 3): block i at height (i + 0.5) * size."""
    bx, by = np.asarray(block_x, float), np.asarray(block_y, float)
    z = (np.arange(len(bx)) + 0.5) * size
    return np.stack([bx, by, z], axis=1)


def run_once(world: _World, start: np.ndarray, angles: np.ndarray, force: float, params: PhysicsParams):
    """One simulation from `start` (n, 3). Returns (fell, moved_fraction)."""
    c = world.client
    bodies = world.place(start, params)
    n_steps, n_force = params.n_steps, params.n_force_steps
    top_z0 = start[-1, 2]

    rest_checks = 0
    holding = params.holding_force()
    check_every = max(1, int(round(CHECK_SECONDS / params.dt)))
    for k in range(n_steps):
        if k < n_force and force > 0:
            push(c, bodies[0], k, angles, force, params)
        pb.stepSimulation(physicsClientId=c)
        done = k + 1
        if not params.early_stop or done % check_every or done >= n_steps:
            continue
        decided, quiet = _check(c, bodies, start, top_z0, params, done < n_force and force > holding)
        if decided:
            break
        rest_checks = rest_checks + 1 if quiet else 0
        if rest_checks >= REST_CHECKS:
            break

    return outcome(c, bodies, start, params)


def push(c: int, bottom: int, step: int, angles: np.ndarray, force: float, params: PhysicsParams):
    """The perturbation before step `step`: `force` N horizontally, in that 1/force_hz interval's
    direction, at the centre of the bottom block's bottom face where the block is now (it may have slid
    or tilted). pybullet clears external forces after every step, so this is called on every step."""
    a = angles[min(_direction_index(step, params), len(angles) - 1)]
    pos, orn = pb.getBasePositionAndOrientation(bottom, physicsClientId=c)
    rot, half = pb.getMatrixFromQuaternion(orn), params.block_size / 2
    at = (pos[0] - rot[2] * half, pos[1] - rot[5] * half, pos[2] - rot[8] * half)
    pb.applyExternalForce(bottom, -1, (force * math.cos(a), force * math.sin(a), 0.0), at, pb.WORLD_FRAME,
                          physicsClientId=c)


def outcome(c: int, bodies: list[int], start: np.ndarray, params: PhysicsParams) -> tuple[bool, float]:
    """(fell, moved_fraction) of a run that ends now: the top block's height changed by more than
    fall_threshold; the fraction of blocks whose centre travelled more than move_threshold."""
    end = np.array([pb.getBasePositionAndOrientation(b, physicsClientId=c)[0] for b in bodies])
    fell = abs(end[-1, 2] - start[-1, 2]) > params.fall_threshold
    moved = np.linalg.norm(end - start, axis=1) > params.move_threshold
    return bool(fell), float(moved.mean())


def _check(c: int, bodies: list[int], start: np.ndarray, top_z0: float, params: PhysicsParams,
           pushed: bool) -> tuple[bool, bool]:
    """(decided, quiet) after a step; `pushed`: a force able to slide the bottom block still acts.

    Not while pushed: the force can shove a moved block back inside the threshold. Otherwise, once the
    top block has clearly fallen (dropped by more than twice the threshold; blocks do not climb back, so
    the fall is settled), decided: every block has moved for good; quiet: every block has moved for
    good or is at rest (slower than REST_SPEED). A block has moved for good when it is more than
    move_threshold from its start and either at rest or too far to slide back inside it on friction
    alone (its horizontal v^2 / (2 mu g)): a moved block still sliding towards its start, as one the
    force has just let go, can end inside. Before the fall: quiet when every block is at rest in a stack
    that stands. Reads only what the answer needs, stopping at the first block that settles it: plain
    Python on a few floats, since numpy's per-call cost was most of a check, and a check every two steps
    cost as much as a step."""
    if pushed:
        return False, False
    z = pb.getBasePositionAndOrientation(bodies[-1], physicsClientId=c)[0][2]
    if not top_z0 - z > 2 * params.fall_threshold:  # not fallen
        return False, all(_at_rest(c, b) for b in bodies) and _stands(c, bodies, params)
    thr, decel = params.move_threshold, params.friction * params.gravity
    all_moved = True
    for b, (x0, y0, z0) in zip(bodies, start.tolist()):
        (x, y, z), _ = pb.getBasePositionAndOrientation(b, physicsClientId=c)
        d = math.sqrt((x - x0) ** 2 + (y - y0) ** 2 + (z - z0) ** 2)
        v, w = pb.getBaseVelocity(b, physicsClientId=c)
        resting = _slow(v, w)
        if d <= thr:
            all_moved = False
            if not resting:
                return False, False
        elif not resting and not (decel > 0 and d - (v[0] ** 2 + v[1] ** 2) / (2 * decel) > thr):
            return False, False
    return all_moved, True


def _stands(c: int, bodies: list[int], params: PhysicsParams) -> bool:
    """The stack as it is now stands by itself: every block flat on the one below at its level's height,
    and the centre-of-mass rule holds for the current positions. A resting stack that passes it stays
    (no force, or one that cannot slide the bottom block and has no tipping moment); one that fails it
    is at rest only on its way to tipping over, which Bullet starts slowly (about 1 cm/s after 0.2 s)."""
    size, xs, ys = params.block_size, [], []
    for i, b in enumerate(bodies):
        (x, y, z), orn = pb.getBasePositionAndOrientation(b, physicsClientId=c)
        up = pb.getMatrixFromQuaternion(orn)[8]  # the block's z axis, upwards component
        if up < UPRIGHT_COS or abs(z - (i + 0.5) * size) > LEVEL_TOLERANCE:
            return False
        xs.append(x)
        ys.append(y)
    return bool(is_stable(np.array(xs), np.array(ys), size))


def _at_rest(c: int, body: int) -> bool:
    return _slow(*pb.getBaseVelocity(body, physicsClientId=c))


def _slow(v, w) -> bool:
    """A body moving (v, m/s) and turning (w, rad/s) slower than REST_SPEED on every axis."""
    return max(abs(v[0]), abs(v[1]), abs(v[2]), abs(w[0]), abs(w[1]), abs(w[2])) < REST_SPEED


def check_towers(towers) -> list[tuple[np.ndarray, np.ndarray]]:
    """The candidate towers as float arrays, or a ValueError naming towers[i] and what is wrong with it."""
    if len(towers) == 0:
        raise ValueError("towers: need at least one candidate tower")
    out = []
    for i, t in enumerate(towers):
        bx, by = (np.asarray(a, float) for a in t)
        if bx.ndim != 1 or bx.shape != by.shape or len(bx) < 1:
            raise ValueError(f"towers[{i}]: block_x and block_y must be 1-D of equal length >= 1, "
                             f"got shapes {bx.shape} and {by.shape}")
        if not (np.all(np.isfinite(bx)) and np.all(np.isfinite(by))):
            raise ValueError(f"towers[{i}]: block positions must be finite")
        out.append((bx, by))
    return out


def simulate_falls(towers, sigma: float, phi: float, n_runs: int, seed_parts: tuple,
                   params: PhysicsParams) -> dict:
    """n_runs noisy simulations; run r starts from towers[r % len(towers)] plus N(0, sigma^2) noise on
    every block's x and y, its draws from rng_for(*seed_parts, r, sigma, phi).

    Returns dict(falls=bool (n_runs,), moved_fraction=float (n_runs,)): the fall outcome of each run
    and the fraction of its blocks whose centre moved more than params.move_threshold."""
    towers = check_towers(towers)
    if not (sigma >= 0 and math.isfinite(sigma)):
        raise ValueError(f"sigma: must be a finite number >= 0, got {sigma!r}")
    if not (phi >= 0 and math.isfinite(phi)):
        raise ValueError(f"phi: must be a finite number >= 0, got {phi!r}")
    if not (isinstance(n_runs, (int, np.integer, float)) and math.isfinite(n_runs)) or int(n_runs) != n_runs \
            or n_runs < 1:
        raise ValueError(f"n_runs: must be an integer >= 1, got {n_runs!r}")
    world = _world()
    world.reset(params)
    falls = np.zeros(n_runs, bool)
    moved = np.zeros(n_runs, float)
    # Runs with identical inputs (at sigma = 0 the same start, and no force or the same directions) are
    # simulated once: the same run in a fresh world. Simulating them again would only add the world's
    # history to them (see _World), e.g. the perfect IPE's 20 runs of a tower at sigma = 0, phi = 0.
    done: dict[tuple, tuple[bool, float]] = {}
    for r in range(int(n_runs)):
        bx, by = towers[r % len(towers)]
        rng = rng_for(*seed_parts, r, float(sigma), float(phi))
        noise, angles = _run_draws(rng, len(bx), sigma, params)
        start = start_positions(bx + noise[:, 0], by + noise[:, 1], params.block_size)
        force = params.force_newtons(phi, len(bx))
        key = (start.tobytes(), angles.tobytes() if force > 0 else b"")  # phi is the call's
        if key not in done:
            done[key] = run_once(world, start, angles, force, params)
        falls[r], moved[r] = done[key]
    return {"falls": falls, "moved_fraction": moved}


def p_fall(towers, sigma: float, phi: float, n_runs: int, seed_parts: tuple, params: PhysicsParams) -> float:
    """The IPE's probability that the scene falls: the fraction of its noisy runs that fell."""
    return float(simulate_falls(towers, sigma, phi, n_runs, seed_parts, params)["falls"].mean())
