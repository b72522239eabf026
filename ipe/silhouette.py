"""Block masks of hypothetical towers, rendered in numpy for the vision's likelihood.

A pixel belongs to a block iff the ray from the eye through the pixel's sample point meets the
block's cube: for a convex box that is exactly the convex hull of its eight projected corners, and
the union over blocks is the tower's block mask. The rays come from the same view and projection
matrices pybullet uses, and the sample point is the pixel centre, as in TinyRenderer (tested against
its segmentation mask). Each block is tested only inside a small window around its projected
bounding box, so the cost per block is a few hundred pixels, not the whole image; many towers are
rendered in one call (batch dimension first).
"""
from __future__ import annotations

import numpy as np

from ipe.camera import Camera

# Where TinyRenderer samples pixel (row r, column c), in pixel units from the image's top-left
# corner: it rasterises at integer framebuffer coordinates x = c, y = H - 1 - r (y up) and flips the
# image, so the sample point is (c + 0, r + 1). Measured: these offsets reproduce its segmentation
# mask, the "pixel centre" (0.5, 0.5) misses by half a pixel.
TINY_COL_OFFSET, TINY_ROW_OFFSET = 0.0, 1.0


def pooled_offsets(k: int) -> tuple[float, float]:
    """Sample point (col, row offsets) of a pixel of an image that is a TinyRenderer render k times
    larger averaged over k x k blocks: the mean of the k x k sample points, in the small image's
    pixel units. k = 1 gives TinyRenderer's own; k = 2 gives (0.25, 0.75)."""
    return (TINY_COL_OFFSET + (k - 1) / 2) / k, (TINY_ROW_OFFSET + (k - 1) / 2) / k


class SilhouetteRenderer:
    """Renders block masks (batch, view, height, width) for towers seen from fixed cameras."""

    def __init__(self, cams: list[Camera], width: int, size: float = 1.0,
                 col_offset: float = TINY_COL_OFFSET, row_offset: float = TINY_ROW_OFFSET):
        self.cams, self.width, self.size = list(cams), int(width), float(size)
        self.col_offset, self.row_offset = col_offset, row_offset
        w = self.width
        ndc_x = 2.0 * (np.arange(w) + col_offset) / w - 1.0  # columns, left to right
        ndc_y = 1.0 - 2.0 * (np.arange(w) + row_offset) / w  # rows, top to bottom (image order)
        # A pixel's ray direction in world space is a_c * side + b_r * up + forward: a sum of a column
        # term and a row term, so a window's rays are an outer sum, built without any 2-D gather.
        cols, rows, eyes = [], [], []
        for cam in self.cams:
            view, proj = cam.view_matrix(), cam.projection_matrix()
            side, up, forward = view[0, :3], view[1, :3], -view[2, :3]
            cols.append((ndc_x / proj[0, 0])[:, None] * side)
            rows.append((ndc_y / proj[1, 1])[:, None] * up + forward)
            eyes.append(cam.eye)
        self.eyes = np.array(eyes)  # (V, 3)
        self.col_dirs, self.row_dirs = np.array(cols), np.array(rows)  # (V, W, 3) each
        self._pv = np.array([c.projection_matrix() @ c.view_matrix() for c in self.cams])  # (V, 4, 4)

    @property
    def n_views(self) -> int:
        return len(self.cams)

    def _pixel_boxes(self, bx, by):
        """Pixel-space bounding boxes (B, V, M, 4: u_min, u_max, v_min, v_max) of every block."""
        B, M = bx.shape
        h = self.size / 2
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
        centres = np.stack([bx, by, np.broadcast_to((np.arange(M) + 0.5) * self.size, (B, M))], axis=-1)
        pts = centres[:, :, None, :] + h * signs  # (B, M, 8, 3)
        V = len(self.cams)
        # one GEMM for every corner in every view (einsum was 5x slower here)
        clip = pts.reshape(-1, 3) @ self._pv[:, :, :3].transpose(2, 0, 1).reshape(3, V * 4)
        clip = (clip + self._pv[:, :, 3].reshape(V * 4)).reshape(B, M, 8, V, 4)
        u = (clip[..., 0] / clip[..., 3] + 1.0) * (self.width / 2)  # (B, M, 8, V)
        v = (1.0 - clip[..., 1] / clip[..., 3]) * (self.width / 2)
        t = lambda a: a.transpose(0, 2, 1)  # (B, M, V) -> (B, V, M)
        return t(u.min(2)), t(u.max(2)), t(v.min(2)), t(v.max(2))

    def render(self, bx, by, n_blocks) -> np.ndarray:
        """Masks (B, V, W, W) bool of towers bx, by (B, M) of which the first n_blocks (B,) exist.

        Afterwards `extent` = (row_lo, row_hi, col_lo, col_hi): no mask pixel of the batch lies
        outside rows row_lo:row_hi and columns col_lo:col_hi (the likelihood blurs only that crop)."""
        bx, by = np.atleast_2d(np.asarray(bx, float)), np.atleast_2d(np.asarray(by, float))
        n_blocks = np.broadcast_to(np.asarray(n_blocks), bx.shape[:1])
        B, M = bx.shape
        V, W = self.n_views, self.width
        umin, umax, vmin, vmax = self._pixel_boxes(bx, by)
        # first and last pixel whose sample point lies inside each bounding box
        c_lo, c_hi = np.ceil(umin - self.col_offset).astype(int), np.floor(umax - self.col_offset).astype(int)
        r_lo, r_hi = np.ceil(vmin - self.row_offset).astype(int), np.floor(vmax - self.row_offset).astype(int)
        exists = np.arange(M)[None, :] < n_blocks[:, None]  # (B, M)
        ex = np.broadcast_to(exists[:, None, :], (B, V, M))
        out = np.zeros((B, V, W, W), bool)
        self.extent = (0, 0, 0, 0)
        if not ex.any():
            return out
        # one window size for the whole batch: the largest box, so no block is ever cut
        S = int(min(W, max(1, (c_hi - c_lo)[ex].max() + 1, (r_hi - r_lo)[ex].max() + 1)))
        c0 = np.clip(c_lo, 0, W - S)
        r0 = np.clip(r_lo, 0, W - S)
        self.extent = (int(r0[ex].min()), int(r0[ex].max()) + S, int(c0[ex].min()), int(c0[ex].max()) + S)
        # all levels at once: windows of one image may overlap, so hits are set, never or-ed in place
        L = int(n_blocks.max())
        ar = np.arange(S)
        vi = np.arange(V)[None, :, None, None]
        rows = r0[:, :, :L, None] + ar  # (B, V, L, S)
        cols = c0[:, :, :L, None] + ar
        rd, cd = self.row_dirs[vi, rows], self.col_dirs[vi, cols]  # (B, V, L, S, 3)
        h = self.size / 2
        corner = (bx[:, :L] - h, by[:, :L] - h, np.broadcast_to(np.arange(L) * self.size, (B, L)))
        t_in = t_out = None
        for k in range(3):  # slab test, one axis at a time (small last axes are slow in numpy)
            with np.errstate(divide="ignore", invalid="ignore"):
                inv = 1.0 / (rd[..., :, None, k] + cd[..., None, :, k])  # (B, V, L, S, S)
            rel = (corner[k][:, None, :] - self.eyes[None, :, k, None])[..., None, None]
            # a ray parallel to a slab gets -inf..inf inside it and an empty range outside
            t1, t2 = rel * inv, (rel + self.size) * inv
            lo_k, hi_k = np.minimum(t1, t2), np.maximum(t1, t2)
            t_in = lo_k if t_in is None else np.maximum(t_in, lo_k)
            t_out = hi_k if t_out is None else np.minimum(t_out, hi_k)
        hit = (t_out >= t_in) & (t_out > 0) & ex[:, :, :L, None, None]
        img = (np.arange(B)[:, None] * V + np.arange(V)[None, :]) * (W * W)  # (B, V) flat image starts
        idx = img[:, :, None, None, None] + rows[..., :, None] * W + cols[..., None, :]
        out.reshape(-1)[idx[hit]] = True
        return out
        # one window size for the whole batch: the largest box, so no block is ever cut
        S = int(min(W, max(1, (c_hi - c_lo)[ex].max() + 1, (r_hi - r_lo)[ex].max() + 1)))
        c0 = np.clip(c_lo, 0, W - S)
        r0 = np.clip(r_lo, 0, W - S)
        self.extent = (int(r0[ex].min()), int(r0[ex].max()) + S, int(c0[ex].min()), int(c0[ex].max()) + S)
        ar = np.arange(S)
        vi = np.arange(V)[None, :, None]
        img = (np.arange(B)[:, None] * V + np.arange(V)[None, :]) * (W * W)  # (B, V) flat image starts
        flat = out.reshape(-1)
        h = self.size / 2
        for m in range(int(n_blocks.max())):  # one level at a time: no two windows share an image
            rows = r0[:, :, m, None] + ar  # (B, V, S)
            cols = c0[:, :, m, None] + ar
            rd, cd = self.row_dirs[vi, rows], self.col_dirs[vi, cols]  # (B, V, S, 3)
            corner = (bx[:, m] - h, by[:, m] - h, np.full(B, m * self.size))
            t_in = t_out = None
            for k in range(3):  # slab test, one axis at a time (small last axes are slow in numpy)
                with np.errstate(divide="ignore", invalid="ignore"):
                    inv = 1.0 / (rd[..., :, None, k] + cd[..., None, :, k])  # (B, V, S, S)
                rel = (corner[k][:, None] - self.eyes[None, :, k])[:, :, None, None]
                # a ray parallel to a slab gets -inf..inf inside it and an empty range outside
                t1, t2 = rel * inv, (rel + self.size) * inv
                lo_k, hi_k = np.minimum(t1, t2), np.maximum(t1, t2)
                t_in = lo_k if t_in is None else np.maximum(t_in, lo_k)
                t_out = hi_k if t_out is None else np.minimum(t_out, hi_k)
            hit = (t_out >= t_in) & (t_out > 0) & ex[:, :, m, None, None]
            idx = img[:, :, None, None] + rows[..., :, None] * W + cols[..., None, :]
            flat[idx] |= hit
        return out
        # one window size for the whole batch: the largest box, so no block is ever cut
        S = int(min(W, max(1, (c_hi - c_lo)[ex].max() + 1, (r_hi - r_lo)[ex].max() + 1)))
        c0 = np.clip(c_lo, 0, W - S)
        r0 = np.clip(r_lo, 0, W - S)
        self.extent = (int(r0[ex].min()), int(r0[ex].max()) + S, int(c0[ex].min()), int(c0[ex].max()) + S)
        ar = np.arange(S)
        vi = np.arange(V)[None, :, None]
        img = (np.arange(B)[:, None] * V + np.arange(V)[None, :]) * (W * W)  # (B, V) flat image starts
        flat = out.reshape(-1)
        h = self.size / 2
        for m in range(int(n_blocks.max())):  # one level at a time: no two windows share an image
            rows = r0[:, :, m, None] + ar  # (B, V, S)
            cols = c0[:, :, m, None] + ar
            d = self.row_dirs[vi, rows][..., :, None, :] + self.col_dirs[vi, cols][..., None, :, :]
            with np.errstate(divide="ignore", invalid="ignore"):
                inv = 1.0 / d  # (B, V, S, S, 3)
            lo = np.stack([bx[:, m] - h, by[:, m] - h, np.full(B, m * self.size)], axis=-1)  # (B, 3)
            rel_lo = (lo[:, None, :] - self.eyes[None])[:, :, None, None, :]  # (B, V, 1, 1, 3)
            t1 = rel_lo * inv  # a ray parallel to a slab gets -inf..inf inside it, an empty range outside
            t2 = (rel_lo + self.size) * inv
            t_in = np.minimum(t1, t2).max(-1)
            t_out = np.maximum(t1, t2).min(-1)
            hit = (t_out >= t_in) & (t_out > 0) & ex[:, :, m, None, None]
            idx = img[:, :, None, None] + rows[..., :, None] * W + cols[..., None, :]
            flat[idx] |= hit
        return out


def tower_masks(renderer: SilhouetteRenderer, block_x, block_y) -> np.ndarray:
    """Masks (V, W, W) of one tower."""
    bx = np.asarray(block_x, float)[None]
    return renderer.render(bx, np.asarray(block_y, float)[None], np.array([bx.shape[1]]))[0]
