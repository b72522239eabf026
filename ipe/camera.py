"""Cameras: the stimulus camera drawn per scene, the IPE's three fixed viewpoints, and projection.

The matrices are OpenGL's lookAt and perspective, exactly as pybullet's computeViewMatrix and
computeProjectionMatrixFOV build them (tested), so numpy code can project what TinyRenderer draws.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from ipe import libm

NEAR, FAR = 0.1, 100.0
# The IPE's fixed views do not know the scene: they aim at a point 2.5 m up the tower axis with a
# field of view wide enough for towers of up to six blocks (the vision's largest hypothesis).
VIEW_TARGET_Z = 2.5
VIEW_FOV_DEG = 40.0


@dataclass(frozen=True)
class Camera:
    r: float  # cylindrical coordinates of the eye, about the vertical axis through the bottom block
    theta: float  # radians
    z: float
    target: tuple  # (x, y, z) the camera aims at
    roll_deg: float  # rotation about the line of sight
    fov_deg: float

    @property
    def eye(self) -> np.ndarray:
        return np.array([self.r * libm.cos(self.theta), self.r * libm.sin(self.theta), self.z])

    def up(self) -> np.ndarray:
        """World up, rolled about the line of sight by roll_deg (Rodrigues' rotation)."""
        f = _unit(np.asarray(self.target, float) - self.eye)
        up = np.array([0.0, 0.0, 1.0])
        a = np.radians(self.roll_deg)
        return up * libm.cos(a) + _cross(f, up) * libm.sin(a) + f * np.dot(f, up) * (1 - libm.cos(a))

    def view_matrix(self) -> np.ndarray:
        return self._view.copy()

    @cached_property  # a frozen camera's matrices never change; a scene's camera is used several times
    def _view(self) -> np.ndarray:
        eye, target = self.eye, np.asarray(self.target, float)
        f = _unit(target - eye)
        s = _unit(_cross(f, self.up()))
        u = _cross(s, f)
        m = np.eye(4)
        m[0, :3], m[1, :3], m[2, :3] = s, u, -f
        m[:3, 3] = -m[:3, :3] @ eye
        return m

    def projection_matrix(self, aspect: float = 1.0) -> np.ndarray:
        f = 1.0 / libm.tan(np.radians(self.fov_deg) / 2)
        m = np.zeros((4, 4))
        m[0, 0], m[1, 1] = f / aspect, f
        m[2, 2] = (FAR + NEAR) / (NEAR - FAR)
        m[2, 3] = 2 * FAR * NEAR / (NEAR - FAR)
        m[3, 2] = -1.0
        return m

    @cached_property
    def _pybullet_matrices(self) -> tuple[list, list]:
        return (self._view.T.ravel().tolist(), self.projection_matrix().T.ravel().tolist())

    def pybullet_matrices(self) -> tuple[list, list]:
        """(viewMatrix, projectionMatrix) as the flat column-major lists getCameraImage takes."""
        return self._pybullet_matrices

    def as_record(self) -> dict:
        tx, ty, tz = self.target
        return {"cam_r": self.r, "cam_theta": self.theta, "cam_z": self.z, "cam_target_x": tx,
                "cam_target_y": ty, "cam_target_z": tz, "cam_roll_deg": self.roll_deg, "cam_fov_deg": self.fov_deg}

    @classmethod
    def from_record(cls, rec: dict) -> "Camera":
        return cls(rec["cam_r"], rec["cam_theta"], rec["cam_z"],
                   (rec["cam_target_x"], rec["cam_target_y"], rec["cam_target_z"]),
                   rec["cam_roll_deg"], rec["cam_fov_deg"])


@dataclass(frozen=True)
class CameraDistribution:
    """The paper's camera: r ~ N(11, 0.3^2), theta ~ U(0, pi/2), z ~ N(3, 0.01^2), aimed at the tower's
    centre plus N(0, 0.2^2) per axis, rolled by N(0, 2^2) degrees."""
    r_mean: float = 11.0
    r_sd: float = 0.3
    z_mean: float = 3.0
    z_sd: float = 0.01
    target_sd: float = 0.2
    roll_sd_deg: float = 2.0
    fov_deg: float = 32.0


def tower_centre(block_x, block_y, size: float = 1.0) -> np.ndarray:
    n = len(block_x)
    return np.array([np.mean(block_x), np.mean(block_y), n * size / 2])


AZIMUTH_RANGE = (0.0, np.pi / 2)  # the stimuli's camera azimuths (theta), radians
RESTRICTED_DEG = 15.0  # Experiment 3's restricted camera: within this of perpendicular to the deviation
# Bumped when the restricted camera's rule changes (2: drawn inside AZIMUTH_RANGE, where the CNNs were
# trained; before, anywhere on the circle, three quarters of those views unlike any training image)
RESTRICTED_RULE = 2


def restricted_azimuths(across: float) -> tuple[float, float]:
    """The azimuths (lo, hi) of Experiment 3's restricted camera for a deviation along `across`: within
    RESTRICTED_DEG of perpendicular to it, and inside the stimuli's AZIMUTH_RANGE where that range
    meets them. Of the two perpendicular azimuths the one nearer the range is used; a direction with
    neither inside it (a catch trial's) gets the nearer one's full +-RESTRICTED_DEG."""
    lo_r, hi_r = AZIMUTH_RANGE
    mid, half = (lo_r + hi_r) / 2, np.radians(RESTRICTED_DEG)

    def off(u):  # signed distance on the circle from the range's middle
        return (u - mid + np.pi) % (2 * np.pi) - np.pi

    u = min((across + np.pi / 2, across - np.pi / 2), key=lambda a: abs(off(a)))
    u = mid + off(u)
    lo, hi = max(u - half, lo_r), min(u + half, hi_r)
    return (lo, hi) if lo <= hi else (u - half, u + half)


def sample_camera(rng, block_x, block_y, dist: CameraDistribution, size: float = 1.0,
                  facing_across: float | None = None, max_tries: int = 100) -> Camera:
    """Draw a camera that sees every block. With `facing_across` (a horizontal direction, radians), the
    restricted camera of Experiment 3: a stimulus camera whose line of sight is within 15 degrees of
    perpendicular to that direction, so a deviation along it is seen side-on (restricted_azimuths)."""
    centre = tower_centre(block_x, block_y, size)
    for _ in range(max_tries):
        r = rng.normal(dist.r_mean, dist.r_sd)
        if facing_across is None:
            theta = rng.uniform(*AZIMUTH_RANGE)
        else:
            theta = rng.uniform(*restricted_azimuths(facing_across)) % (2 * np.pi)
        z = rng.normal(dist.z_mean, dist.z_sd)
        target = tuple(float(c) for c in centre + rng.normal(0.0, dist.target_sd, size=3))
        cam = Camera(float(r), float(theta), float(z), target, float(rng.normal(0.0, dist.roll_sd_deg)), dist.fov_deg)
        if blocks_in_view(block_x, block_y, cam, size):
            return cam
    raise RuntimeError(f"no camera in {max_tries} draws sees the whole tower (fov {dist.fov_deg} deg)")


def fixed_views(step_deg: float = 45.0, dist: CameraDistribution = CameraDistribution()) -> list[Camera]:
    """The IPE's three fixed viewpoints: mean distance and height, rotated by step_deg about the tower."""
    return [Camera(dist.r_mean, float(np.radians(k * step_deg)), dist.z_mean, (0.0, 0.0, VIEW_TARGET_Z), 0.0,
                   VIEW_FOV_DEG) for k in range(3)]


def block_corners(block_x, block_y, size: float = 1.0) -> np.ndarray:
    """(n, 8, 3) corners of the axis-aligned cubes."""
    n = len(block_x)
    h = size / 2
    centres = np.stack([np.asarray(block_x, float), np.asarray(block_y, float), (np.arange(n) + 0.5) * size], axis=1)
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
    return centres[:, None, :] + h * signs[None, :, :]


def project(points: np.ndarray, cam: Camera) -> np.ndarray:
    """World points (..., 3) -> normalised device coordinates (..., 3); x right, y up, in [-1, 1] if seen."""
    p = np.concatenate([points, np.ones(points.shape[:-1] + (1,))], axis=-1)
    clip = p @ (cam.projection_matrix() @ cam._view).T
    return clip[..., :3] / clip[..., 3:4]


def blocks_in_view(block_x, block_y, cam: Camera, size: float = 1.0, margin: float = 0.02) -> bool:
    ndc = project(block_corners(block_x, block_y, size), cam)
    return bool(np.all(np.abs(ndc[..., :2]) <= 1.0 - margin) and np.all(np.abs(ndc[..., 2]) < 1.0))


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The cross product of two 3-vectors: np.cross costs 0.1 ms in its axis handling, a third of the time
    it takes to make a scene."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)
