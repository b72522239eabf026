"""Stimulus rendering with pybullet's TinyRenderer (CPU, no display).

The world is the paper's experiment field, 30 x 30 m with 4 m walls, and the tower. TinyRenderer
spends most of its time shading large triangles: at 256 px the floor alone took 9 of a 12.7 ms image,
and the walls took it to 19.5 ms (measured). The field is flat, axis-aligned and uniformly shaded
(TinyRenderer's light is directional and its specular term ignores the viewer), so the renderer
draws only the blocks and paints the field itself: each background pixel (depth buffer at the far
plane) gets the colour of the first field surface its line of sight meets. The colours are read
from TinyRenderer's own render of each surface, and a test checks the painted field against
TinyRenderer drawing real field bodies (only pixels on the field's edges may differ). With shadows,
which fall on the field, the field is made of real bodies instead (about 3x slower).

One `TowerRenderer` owns a DIRECT client and a pool of block bodies that are moved, not recreated,
between scenes: body creation costs more than the pose update.
"""
from __future__ import annotations

import io
import struct
import zlib
from collections import OrderedDict

import numpy as np
from PIL import Image

from ipe import libm
from ipe.camera import Camera
from ipe.engine import pb

# Part of every stimulus dataset's digest; bumped whenever a change can alter a pixel (2: the field painted,
# with its walls; 3: render.walls=false tiled with the wall regions told apart, 133f139, after 2 was set).
RENDERER_VERSION = 3
FIELD_HALF = 15.0  # the 30 x 30 m field
WALL_HEIGHT = 4.0
LIGHT_POSITION = (4.0, 6.0, 16.0)  # one light, 16 m high
PARKED = (500.0, 500.0, -500.0)  # beyond the far plane: where unused blocks wait
FLOOR_RGBA = (0.55, 0.55, 0.52, 1.0)
WALL_RGBA = (0.78, 0.78, 0.75, 1.0)
# Saturated block colours, bottom block first; the field and the sky are grey or white, so a block is
# any clearly coloured pixel (this is how the vision reads block masks from the RGB stimulus).
BLOCK_RGBA = ((0.85, 0.15, 0.15, 1), (0.15, 0.35, 0.85, 1), (0.95, 0.75, 0.10, 1),
              (0.15, 0.70, 0.25, 1), (0.65, 0.20, 0.80, 1), (0.95, 0.45, 0.10, 1))
# Field surfaces, in the painter's label order (0 is the sky): the floor, then the walls at
# x = -15, x = +15, y = -15, y = +15, as (half extents, centre, inward normal) of a 0.1 m thick box.
_T = 0.05
FIELD_SURFACES = (
    ((FIELD_HALF, FIELD_HALF, _T), (0.0, 0.0, -_T), (0, 0, 1)),
    ((_T, FIELD_HALF, WALL_HEIGHT / 2), (-FIELD_HALF - _T, 0.0, WALL_HEIGHT / 2), (1, 0, 0)),
    ((_T, FIELD_HALF, WALL_HEIGHT / 2), (FIELD_HALF + _T, 0.0, WALL_HEIGHT / 2), (-1, 0, 0)),
    ((FIELD_HALF, _T, WALL_HEIGHT / 2), (0.0, -FIELD_HALF - _T, WALL_HEIGHT / 2), (0, 1, 0)),
    ((FIELD_HALF, _T, WALL_HEIGHT / 2), (0.0, FIELD_HALF + _T, WALL_HEIGHT / 2), (0, -1, 0)),
)
BACKGROUND_DEPTH = 0.99999  # TinyRenderer leaves 0.9999999 where nothing was drawn


class TowerRenderer:
    def __init__(self, size: float = 1.0, shadows: bool = False, walls: bool = True,
                 painted_field: bool | None = None):
        """painted_field: paint the field instead of drawing it (default: unless shadows are on)."""
        self.size, self.shadows, self.walls = size, shadows, walls
        self.painted = (not shadows) if painted_field is None else painted_field
        if self.painted and shadows:
            raise ValueError("painted_field: a painted field cannot receive shadows; use painted_field=False")
        self.client = pb.connect(pb.DIRECT)
        self._surfaces = FIELD_SURFACES if walls else FIELD_SURFACES[:1]
        if self.painted:
            self._palette = self._surface_colours()
            self._palette32 = np.concatenate([self._palette, np.full((len(self._palette), 1), 255, np.uint8)],
                                             1).view(np.uint32).ravel()
            self._labels: OrderedDict = OrderedDict()  # (camera, w, h) -> surface label per pixel
        else:
            for half, centre, _ in self._surfaces:
                self._box(half, centre, _surface_rgba(centre))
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

    def camera_image(self, view, proj, width, height, flags):
        """pybullet's getCameraImage on this world, with the stimuli's light and renderer."""
        return pb.getCameraImage(width, height, view, proj, lightDirection=LIGHT_POSITION,
                                 lightDistance=LIGHT_POSITION[2], shadow=int(self.shadows),
                                 renderer=pb.ER_TINY_RENDERER, flags=flags, physicsClientId=self.client)

    def _surface_colours(self) -> np.ndarray:
        """(1 + surfaces, 3) uint8: the empty background, then each surface as TinyRenderer shades it,
        read from a tiny render of that surface alone, seen head-on from inside the field."""
        proj = pb.computeProjectionMatrixFOV(40.0, 1.0, 0.1, 100.0)
        colours = []
        for half, centre, normal in ((None, None, (0, 0, 1)),) + self._surfaces:
            body = None if half is None else self._box(half, centre, _surface_rgba(centre))
            at = np.array(centre if centre is not None else (0.0, 0.0, 0.0))
            eye = at + 2.0 * np.asarray(normal, float)
            up = (0, 1, 0) if normal[2] else (0, 0, 1)
            view = pb.computeViewMatrix(eye.tolist(), at.tolist(), up)
            rgba = np.asarray(self.camera_image(view, proj, 9, 9, pb.ER_NO_SEGMENTATION_MASK)[2], np.uint8)
            colours.append(rgba.reshape(9, 9, 4)[4, 4, :3])
            if body is not None:
                pb.removeBody(body, physicsClientId=self.client)
        if any((colours[0] == c).all() for c in colours[1:]):
            raise RuntimeError("a field surface rendered in the background colour: check the light")
        return np.array(colours, np.uint8)

    def _field_labels(self, cam: Camera, width: int, height: int) -> np.ndarray:
        """Which field surface (0 = none, the sky) each pixel's line of sight meets first; cached, since
        the IPE's fixed views are the same three cameras for every scene."""
        key = (cam, width, height)
        if key in self._labels:
            self._labels.move_to_end(key)
            return self._labels[key]
        labels = field_labels(cam, width, height, self.walls)
        self._labels[key] = labels
        if len(self._labels) > 8:
            self._labels.popitem(last=False)
        return labels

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
        _, _, rgba, depth, seg = self.camera_image(view, proj, width, height, flags)
        if self.painted:  # on whole RGBA pixels as uint32: a third of the work of per-channel indexing
            rgba = np.asarray(rgba, np.uint8).reshape(-1)  # pybullet returns a fresh, writable array
            pixels = rgba.view(np.uint32)
            background = np.asarray(depth, np.float32).reshape(-1) > BACKGROUND_DEPTH
            np.copyto(pixels, self._palette32[self._field_labels(cam, width, height).reshape(-1)], where=background)
        rgb = _rgb(rgba, width, height)
        if not segmentation:
            return rgb
        seg = np.asarray(seg).reshape(height, width)
        return rgb, np.isin(seg, self._blocks[: len(block_x)])


def _surface_rgba(centre) -> tuple:
    return FLOOR_RGBA if centre[2] < 0 else WALL_RGBA  # the floor is the one box below the ground


def field_labels(cam: Camera, width: int, height: int, walls: bool = True, tile: int = 8) -> np.ndarray:
    """(height, width) uint8: 0 where a pixel's line of sight leaves the field into the sky, 1 where it
    meets the floor, 2..5 the walls at x = -15, x = +15, y = -15, y = +15.

    Each label's region of the image is convex (the rays through one convex face of the field's box,
    the sky's face being its open top), so a tile whose four corner pixels share a label is that label
    throughout: only tiles on an edge are cast pixel by pixel, a tenth of the image, which is what
    makes painting cheaper than drawing. Without walls, their regions are sky; they are still told
    apart while tiling, since the sky alone (all but the floor) is not convex."""
    eye = cam.eye
    if not (abs(eye[0]) < FIELD_HALF and abs(eye[1]) < FIELD_HALF and 0 < eye[2]):
        raise ValueError(f"camera: the painted field needs the eye inside the field, got {eye.round(2).tolist()}")
    labels = _tiled_labels(cam, width, height, tile)
    return labels if walls else np.where(labels >= 2, 0, labels).astype(np.uint8)


def _tiled_labels(cam: Camera, width: int, height: int, tile: int) -> np.ndarray:
    if width % tile or height % tile:
        return _cast(cam, np.arange(width)[None, :], np.arange(height)[:, None], width, height)
    ny, nx = height // tile, width // tile
    ends = np.array([0, tile - 1])
    corner_rows = (np.arange(ny)[:, None] * tile + ends).ravel()  # first and last row of each tile row
    corner_cols = (np.arange(nx)[:, None] * tile + ends).ravel()
    corners = _cast(cam, corner_cols[None, :], corner_rows[:, None], width, height).reshape(ny, 2, nx, 2)
    first = corners[:, 0, :, 0]
    mixed = (corners != first[:, None, :, None]).any(axis=(1, 3))
    labels = np.repeat(np.repeat(first, tile, axis=0), tile, axis=1)
    ti, tj = np.nonzero(mixed)
    if len(ti):
        offs = np.arange(tile)
        rows = (ti[:, None] * tile + offs)[:, :, None]  # (k, tile, 1)
        cols = (tj[:, None] * tile + offs)[:, None, :]  # (k, 1, tile)
        labels.reshape(ny, tile, nx, tile)[ti, :, tj, :] = _cast(cam, cols, rows, width, height)
    return labels


def _cast(cam: Camera, col, row, width: int, height: int) -> np.ndarray:
    """Labels (see field_labels) of the pixels at integer positions (col, row), broadcast together."""
    eye = cam.eye
    t = libm.tan(np.radians(cam.fov_deg) / 2)
    x = ((((col + 0.5) / width) * 2 - 1) * t * (width / height)).astype(np.float32)  # pixel centres in NDC
    y = ((1 - ((row + 0.5) / height) * 2) * t).astype(np.float32)
    rt = cam._view[:3, :3].T  # camera axes in world coordinates (columns)
    dx, dy, dz = (np.float32(rt[k, 0]) * x + np.float32(rt[k, 1]) * y - np.float32(rt[k, 2]) for k in range(3))
    with np.errstate(divide="ignore", invalid="ignore"):
        # how far along the ray it leaves the field's square, through a side at x = +-15 or y = +-15
        tx = (np.copysign(np.float32(FIELD_HALF), dx) - np.float32(eye[0])) / dx
        ty = (np.copysign(np.float32(FIELD_HALF), dy) - np.float32(eye[1])) / dy
        z_exit = np.float32(eye[2]) + np.minimum(tx, ty) * dz  # height there: below 0, the floor came first
    wall_id = np.where(tx <= ty, 2 + (dx > 0), 4 + (dy > 0)).astype(np.uint8)
    return (z_exit <= 0).astype(np.uint8) + wall_id * ((z_exit > 0) & (z_exit <= WALL_HEIGHT))


def _rgb(rgba, width: int, height: int) -> np.ndarray:
    """A contiguous (height, width, 3) copy of the RGBA buffer: Pillow drops the alpha in 0.17 ms, where
    numpy's strided copy of 3 bytes in 4 takes 0.55 ms at 256 px (measured)."""
    rgba = np.ascontiguousarray(rgba, np.uint8)
    return np.asarray(Image.frombuffer("RGBA", (width, height), rgba, "raw", "RGBA", 0, 1).convert("RGB"))


def encode_png(rgb: np.ndarray) -> bytes:
    """A standard 8-bit RGB PNG: row filter 'Up' on every row, zlib level 1.

    A flat-shaded render is mostly rows equal to the row above, which 'Up' turns into zeros: 2.2 kB an
    image in 0.55 ms at 256 px, against 2.9 kB in 1.1 ms unfiltered and 1.3 ms for Pillow's fastest
    setting (measured), which matters beside a 12 ms render."""
    h, w, _ = rgb.shape
    x = np.ascontiguousarray(rgb, np.uint8).reshape(h, w * 3)
    rows = np.empty((h, w * 3 + 1), np.uint8)
    rows[:, 0] = 2  # filter type Up: each byte minus the byte above it (mod 256); the first row's "above" is 0
    rows[0, 1:] = x[0]
    np.subtract(x[1:], x[:-1], out=rows[1:, 1:])

    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data))

    header = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)  # 8 bits, truecolour, no interlace
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(rows, 1))
            + chunk(b"IEND", b""))


def decode_png(data: bytes) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))
