"""Stimulus rendering with pybullet's TinyRenderer (CPU, no display).

One `TowerRenderer` owns a DIRECT client holding the experiment field (a 30 x 30 m floor) and a pool
of block bodies that are moved, not recreated, between scenes: body creation costs more than the pose
update. Measured here (256 px, one core): 12.6 ms an image; walls 4 m high around the field took it
to 19.5 ms and shadows to 42 ms, so both are left out (shadows stay an option).
"""
from __future__ import annotations

import io
import struct
import zlib

import numpy as np
import pybullet as pb
from PIL import Image

from ipe.camera import Camera

FIELD_HALF = 15.0  # the 30 x 30 m field
LIGHT_POSITION = (4.0, 6.0, 16.0)  # one light, 16 m high
PARKED = (500.0, 500.0, -500.0)  # beyond the far plane: where unused blocks wait
FLOOR_RGBA = (0.55, 0.55, 0.52, 1.0)
# Saturated block colours, bottom block first; the floor and the sky are grey, so a block is any
# clearly coloured pixel (this is how the vision reads block masks from the RGB stimulus).
BLOCK_RGBA = ((0.85, 0.15, 0.15, 1), (0.15, 0.35, 0.85, 1), (0.95, 0.75, 0.10, 1),
              (0.15, 0.70, 0.25, 1), (0.65, 0.20, 0.80, 1), (0.95, 0.45, 0.10, 1))


class TowerRenderer:
    def __init__(self, size: float = 1.0, shadows: bool = False):
        self.size, self.shadows = size, shadows
        self.client = pb.connect(pb.DIRECT)
        self._build_field()
        self._blocks: list[int] = []
        self._shown = 0

    def close(self):
        if self.client is not None and pb.isConnected(self.client):
            pb.disconnect(self.client)
        self.client = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _box(self, half, pos, rgba) -> int:
        c = self.client
        vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=half, rgbaColor=rgba, physicsClientId=c)
        return pb.createMultiBody(0, -1, vis, basePosition=pos, physicsClientId=c)

    def _build_field(self):
        self._box([FIELD_HALF, FIELD_HALF, 0.05], [0, 0, -0.05], FLOOR_RGBA)

    def place_tower(self, block_x, block_y):
        n = len(block_x)
        h = self.size / 2
        while len(self._blocks) < n:
            rgba = BLOCK_RGBA[len(self._blocks) % len(BLOCK_RGBA)]
            self._blocks.append(self._box([h, h, h], PARKED, rgba))
        for i, body in enumerate(self._blocks):
            pos = (float(block_x[i]), float(block_y[i]), (i + 0.5) * self.size) if i < n else PARKED
            if i < n or i < self._shown:
                pb.resetBasePositionAndOrientation(body, pos, (0, 0, 0, 1), physicsClientId=self.client)
        self._shown = n

    def render(self, block_x, block_y, cam: Camera, width: int, height: int | None = None,
               segmentation: bool = False):
        """RGB image (height, width, 3) uint8; with segmentation, also the block mask (bool)."""
        height = height or width
        self.place_tower(block_x, block_y)
        view, proj = cam.pybullet_matrices()
        flags = 0 if segmentation else pb.ER_NO_SEGMENTATION_MASK
        _, _, rgba, _, seg = pb.getCameraImage(
            width, height, view, proj, lightDirection=LIGHT_POSITION, lightDistance=LIGHT_POSITION[2],
            shadow=int(self.shadows), renderer=pb.ER_TINY_RENDERER, flags=flags, physicsClientId=self.client)
        rgb = np.asarray(rgba, np.uint8).reshape(height, width, 4)[..., :3]
        if not segmentation:
            return rgb
        seg = np.asarray(seg).reshape(height, width)
        return rgb, np.isin(seg, self._blocks[: len(block_x)])


def encode_png(rgb: np.ndarray) -> bytes:
    """A standard 8-bit RGB PNG: no row filter, zlib level 1.

    Flat-shaded renders compress to ~3 kB like this in 0.8 ms, against 1.3 ms for Pillow's fastest
    setting (measured on 256 px stimuli), which matters beside a 13 ms render."""
    h, w, _ = rgb.shape
    rows = np.concatenate([np.zeros((h, 1), np.uint8), np.ascontiguousarray(rgb, np.uint8).reshape(h, w * 3)], 1)

    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data))

    header = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)  # 8 bits, truecolour, no interlace
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(rows.tobytes(), 1))
            + chunk(b"IEND", b""))


def decode_png(data: bytes) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))
