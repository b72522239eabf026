"""The IPE's Bayesian vision: infer the tower (block positions and number of blocks) from three views.

Observation model (Battaglia et al. 2013, as Zhang et al. 2016 use it): each view's block mask at the
working resolution, blurred with a Gaussian kernel of width blur_sigma pixels; a hypothesis is
rendered the same way and the log-likelihood is -sum over views and pixels of
(blur(hypothesis) - blur(observation))^2 / (2 pixel_sd^2). The observed mask is read from the RGB
stimulus by colour alone (blocks are saturated, floor and sky grey), never from hidden ground truth.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view
from threadpoolctl import threadpool_limits

from ipe.camera import Camera
from ipe.mh import ChainResult, Proposals, TowerPrior, run_chains
from ipe.silhouette import SilhouetteRenderer, pooled_offsets

# Block pixels have max - min channel >= 84 (darkest shaded face) and floor and sky <= 8 in every
# render measured (30 towers x 3 views x 64 and 128 px), so any threshold in between separates them.
SATURATION_THRESHOLD = 40
# A hypothesis' crop side is rounded up to a multiple of this (px), so chains of one rounded shape
# share a batched matmul; larger: fewer, bigger matmuls.
CROP_QUANTUM = 8
# Bumped whenever a change can alter any inferred number, so stored posteriors are not reused across it
# (2: the likelihood in float32 windows and re-rendered per changed block, 41f5fc6, whose posteriors the
# cache did not yet tell apart; 3: each chain's crop its own, not the batch's; 4: those crops summed
# row by row in float64 and a block's hits confined to its own pixel box, b47cc08 and 3d203c5, which
# changed posteriors after 3 was set and did not bump it).
REVISION = 4


class ObservationError(ValueError):
    """An input image that cannot be read as an observation; the message names what is wrong."""


def block_mask_from_rgb(rgb: np.ndarray) -> np.ndarray:
    """Block mask (H, W) bool of an RGB image (H, W, 3) uint8: the clearly coloured pixels."""
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ObservationError(f"expected an RGB image (H, W, 3), got shape {rgb.shape}")
    f = rgb.astype(np.int16)
    return (f.max(-1) - f.min(-1)) >= SATURATION_THRESHOLD


def observation_from_rgb(views: list, resolution: int, names=None, expected_size: int | None = None) -> np.ndarray:
    """Block coverage (V, res, res) float32 in [0, 1] from V RGB views of equal, square size.

    A view of side k * resolution is masked at its own size and averaged over k x k pixel blocks: the
    block's centre is the sample point of the working-resolution pixel, so the coverage is centred
    where the hypothesis renderer samples."""
    out, first = [], None
    for v, rgb in enumerate(views):
        view = names[v] if names else f"view {v}"
        if rgb is None:
            raise ObservationError(f"{view} is missing")
        rgb = np.asarray(rgb)
        if rgb.ndim != 3 or rgb.shape[0] != rgb.shape[1] or rgb.shape[2] != 3:
            raise ObservationError(f"{view}: expected a square RGB image, got shape {rgb.shape}")
        side = rgb.shape[0]
        if expected_size is not None and side != expected_size:
            raise ObservationError(f"{view}: image is {side} x {side} px, expected {expected_size} x {expected_size}")
        if side % resolution:
            raise ObservationError(f"{view}: size {side} px is not a multiple of the working "
                                   f"resolution {resolution} px")
        first = side if first is None else first
        if side != first:
            raise ObservationError(f"{view}: size {side} px differs from the first view's {first} px")
        k = side // resolution
        mask = block_mask_from_rgb(rgb).astype(np.float32)
        out.append(mask.reshape(resolution, k, resolution, k).mean(axis=(1, 3)))
    return np.stack(out)


def blur_matrix(width: int, sigma: float) -> np.ndarray:
    """K (W, W) with K @ img @ K.T = img convolved with a Gaussian of sd sigma px (zero outside)."""
    if sigma == 0:
        return np.eye(width, dtype=np.float32)
    i = np.arange(width)
    d = i[:, None] - i[None, :]
    half = int(np.ceil(4 * sigma))
    z = np.exp(-0.5 * (np.arange(-half, half + 1) / sigma) ** 2).sum()
    # truncated at 4 sigma: the far tail would be float32 denormals, which slow BLAS tenfold
    g = np.where(np.abs(d) <= half, np.exp(-0.5 * (d / sigma) ** 2), 0.0)
    return (g / z).astype(np.float32)


def blur(masks: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Blur (..., W, W) masks with the separable kernel matrix K."""
    return K @ masks.astype(np.float32) @ K.T


class TowerLikelihood:
    """log p(observations | tower) for C chains at once, chain c seeing observation c (V, W, W).

    Incremental: it keeps each chain's current tower (the last accepted state, see `accept`) as
    per-block windows and per-pixel block counts, so a proposal re-renders only the blocks that
    differ from it (one for move_block and birth, none for death) and the union is count > 0.
    `full(X, n)` renders from scratch; the two agree exactly (tested). Chain c's number depends on
    chain c alone, not on the batch it runs in (tested)."""

    def __init__(self, renderer: SilhouetteRenderer, observations: np.ndarray, blur_sigma: float,
                 pixel_sd: float, max_blocks: int = 6):
        obs = np.asarray(observations, np.float32)
        if obs.ndim != 4 or obs.shape[1:] != (renderer.n_views, renderer.width, renderer.width):
            raise ObservationError(f"observations: expected (C, {renderer.n_views}, {renderer.width}, "
                                   f"{renderer.width}), got {obs.shape}")
        self.renderer, self.pixel_sd = renderer, float(pixel_sd)
        self.K = blur_matrix(renderer.width, blur_sigma)
        self.half = int(np.ceil(4 * blur_sigma))  # the kernel's reach
        self.obs_blur = blur(obs, self.K)
        # integral image of obs_blur^2 per chain: the observation's squared sum over any rectangle
        sq = (self.obs_blur.astype(np.float64) ** 2).sum(1)
        self._integral = np.zeros((sq.shape[0], sq.shape[1] + 1, sq.shape[2] + 1))
        self._integral[:, 1:, 1:] = sq.cumsum(1).cumsum(2)
        # K and obs_blur padded by the kernel's reach with zeros (rows/columns outside the image), so a
        # crop's blur has one shape wherever the crop lies and the padding adds exact zeros
        h, W = self.half, renderer.width
        self._K_pad = np.zeros((W + 2 * h, W), np.float32)
        self._K_pad[h:h + W] = self.K
        self._obs_pad = np.zeros(obs.shape[:2] + (W + 2 * h, W + 2 * h), np.float32)
        self._obs_pad[:, :, h:h + W, h:h + W] = self.obs_blur
        self._window_views: dict = {}
        # One window side for every cached block: grown (and the cache re-rendered) whenever a
        # proposal needs a larger one, so no block is ever cut and windows stay tight.
        self.S = 1
        C, V, W, S = obs.shape[0], renderer.n_views, renderer.width, self.S
        self.X, self.n = np.zeros((C, max_blocks, 2)), np.zeros(C, int)  # current state: no blocks
        self.hits = np.zeros((C, max_blocks, V, S, S), bool)
        self.rows = np.zeros((C, max_blocks, V, S), int)
        self.cols = np.zeros((C, max_blocks, V, S), int)
        self.boxes = np.zeros((C, max_blocks, V, 4), int)  # each block's pixel_boxes
        self.counts = np.zeros((C, V, W, W), np.int16)
        self._pending = None

    def _windows(self, arr: np.ndarray, a: int, b: int) -> np.ndarray:
        """sliding_window_view of a fixed array over its last two axes, kept (it costs ~60 us a call)."""
        key = (arr is self._K_pad, a, b)
        if key not in self._window_views:
            self._window_views[key] = sliding_window_view(arr, (a, b), axis=(-2, -1))
        return self._window_views[key]

    def _extents(self, boxes: np.ndarray, exists: np.ndarray):
        """Each chain's crop (C,) r0, r1, c0, c1: the union of its existing blocks' pixel boxes (boxes
        (C, M, V, 4), exists (C, M)), which hold all their hits; empty (r1 <= r0) for a chain without
        blocks."""
        W = self.renderer.width
        b = np.where(exists[:, :, None, None], boxes, np.array([W, 0, W, 0]))
        return b[..., 0].min((1, 2)), b[..., 1].max((1, 2)), b[..., 2].min((1, 2)), b[..., 3].max((1, 2))

    def _score(self, masks: np.ndarray, extents) -> np.ndarray:
        """log-likelihood (C,) of hypothesis masks (C, V, W, W) bool, no pixel outside its chain's
        extent (_extents).

        The hypothesis is zero outside its crop, so its blur is zero outside the crop grown by the
        kernel's reach: blur just that, and take the observation's part outside from the integral
        image. Each chain's crop comes from its own tower only (its side rounded up to CROP_QUANTUM px,
        so that chains of one crop shape share a batched matmul): a chain's number does not depend on
        the chains it runs with (a chunk's other scenes; tested)."""
        W, h, q = self.renderer.width, self.half, CROP_QUANTUM
        I = self._integral
        sse = I[:, -1, -1].copy()  # an empty hypothesis: all of the observation
        r0, r1, c0, c1 = extents
        has = (r1 > r0) & (c1 > c0)
        hq, wq = np.minimum(W, -(-(r1 - r0) // q) * q), np.minimum(W, -(-(c1 - c0) // q) * q)
        r0, c0 = np.minimum(r0, W - hq), np.minimum(c0, W - wq)
        for shape in set(zip(hq[has].tolist(), wq[has].tolist())):
            g = np.nonzero(has & (hq == shape[0]) & (wq == shape[1]))[0]
            a, b = shape
            ra, ca = r0[g], c0[g]
            # each chain's windows, gathered from strided views (no copy until indexed)
            Kr = self._windows(self._K_pad, a + 2 * h, a)[ra, ra]  # (n, a + 2h, a)
            Kc = self._windows(self._K_pad, b + 2 * h, b)[ca, ca]  # (n, b + 2h, b)
            crop = sliding_window_view(masks, (a, b), axis=(2, 3))[g, :, ra, ca]  # (n, V, a, b)
            bh = Kr[:, None] @ crop.astype(np.float32) @ Kc[:, None].transpose(0, 1, 3, 2)
            ob = self._windows(self._obs_pad, a + 2 * h, b + 2 * h)[g, :, ra, ca]
            r = (bh - ob).reshape(len(g), -1)
            # the grown box in image coordinates, for the observation's part outside it
            ea, eb = np.maximum(0, r0[g] - h), np.minimum(W, r0[g] + a + h)
            fa, fb = np.maximum(0, c0[g] - h), np.minimum(W, c0[g] + b + h)
            inside = I[g, eb, fb] - I[g, ea, fb] - I[g, eb, fa] + I[g, ea, fa]
            # a row's pairwise float64 sum depends on that row alone (einsum's does not: a batch of one
            # takes another loop, measured)
            sse[g] = np.square(r).sum(axis=1, dtype=np.float64) + (I[g, -1, -1] - inside)
        return -0.5 * sse / self.pixel_sd ** 2

    def full(self, X: np.ndarray, n: np.ndarray) -> np.ndarray:
        masks = self.renderer.render(X[..., 0], X[..., 1], n)
        exists = np.arange(X.shape[1])[None, :] < n[:, None]
        boxes = np.zeros(X.shape[:2] + (self.renderer.n_views, 4), int)
        boxes[np.nonzero(exists)] = self.renderer.boxes
        return self._score(masks, self._extents(boxes, exists))

    def __call__(self, X: np.ndarray, n: np.ndarray) -> np.ndarray:
        level = np.arange(X.shape[1])[None, :]
        old, new = level < self.n[:, None], level < n[:, None]
        changed = (old != new) | (new & (X != self.X).any(-1))
        counts = self.counts.copy()
        flat = counts.reshape(-1)
        # Counts change level by level: one level's windows lie in different images, so fancy
        # in-place adds see no repeated index (np.add.at handles repeats but was 10x slower).
        ri, rl = np.nonzero(changed & old)  # blocks leaving their current place
        if len(ri):
            idx = self.renderer.flat_index(ri, self.rows[ri, rl], self.cols[ri, rl])
            gone = self.hits[ri, rl]
            for m in np.unique(rl):
                sel = rl == m
                flat[idx[sel]] -= gone[sel]
        ai, al = np.nonzero(changed & new)  # blocks arriving
        boxes = self.renderer.pixel_boxes(X[ai, al, 0], X[ai, al, 1], al)
        if len(ai):
            need = self.renderer.window_size(boxes)
            if need > self.S:
                self._grow(need)
        hit, rows, cols = self.renderer.render_windows(X[ai, al, 0], X[ai, al, 1], al, self.S, boxes)
        if len(ai):
            idx = self.renderer.flat_index(ai, rows, cols)
            for m in np.unique(al):
                sel = al == m
                flat[idx[sel]] += hit[sel]
        self._pending = (X.copy(), n.copy(), counts, ai, al, hit, rows, cols, boxes)
        all_boxes = self.boxes.copy()
        all_boxes[ai, al] = boxes
        return self._score(counts > 0, self._extents(all_boxes, new))

    def _grow(self, S: int) -> None:
        """Re-render the current towers' windows at side S (the counts do not change)."""
        C, M, V = self.hits.shape[:3]
        self.S = S
        self.hits = np.zeros((C, M, V, S, S), bool)
        self.rows, self.cols = np.zeros((C, M, V, S), int), np.zeros((C, M, V, S), int)
        ci, cl = np.nonzero(np.arange(M)[None, :] < self.n[:, None])
        if len(ci):
            h, r, c = self.renderer.render_windows(self.X[ci, cl, 0], self.X[ci, cl, 1], cl, S, self.boxes[ci, cl])
            self.hits[ci, cl], self.rows[ci, cl], self.cols[ci, cl] = h, r, c

    def accept(self, accepted: np.ndarray) -> None:
        """The chains in `accepted` (C,) bool moved to the towers of the last call."""
        X, n, counts, ai, al, hit, rows, cols, boxes = self._pending
        self.X[accepted], self.n[accepted], self.counts[accepted] = X[accepted], n[accepted], counts[accepted]
        sel = accepted[ai]
        ai, al = ai[sel], al[sel]
        self.hits[ai, al], self.rows[ai, al], self.cols[ai, al] = hit[sel], rows[sel], cols[sel]
        self.boxes[ai, al] = boxes[sel]


@dataclass(frozen=True)
class VisionParams:
    """Plain values of the vision's settings (the Ray layer fills them from conf.VisionConf)."""
    steps: int = 5000
    burn_in: int = 1000
    thin: int = 50
    resolution: int = 128  # the views' own size (pool 1): the hypothesis is rendered as the observation is
    blur_sigma: float = 2.0
    pixel_sd: float = 0.05
    prior_sd: float = 0.3
    min_blocks: int = 2
    max_blocks: int = 6
    anneal_steps: int = 500
    view_size: int | None = None  # the side the input views must have (None: any multiple of resolution)
    pool: int = 1  # input side / resolution; > 1: the hypotheses are sampled where the pooled pixels are
    # centred, a 0/1 mask against the views' pooled coverage, which biases the posterior by a few cm

    def prior(self) -> TowerPrior:
        return TowerPrior(self.prior_sd, self.min_blocks, self.max_blocks)


def initial_states(like: TowerLikelihood, prior: TowerPrior) -> tuple[np.ndarray, np.ndarray]:
    """Each chain starts from the straight stack (all blocks at the origin) whose height fits best."""
    C, M = like.obs_blur.shape[0], prior.max_blocks
    X = np.zeros((C, M, 2))
    best_n, best_ll = np.full(C, prior.min_blocks), np.full(C, -np.inf)
    for n in range(prior.min_blocks, prior.max_blocks + 1):
        ll = like(X, np.full(C, n))
        better = ll > best_ll
        best_n[better], best_ll[better] = n, ll[better]
    return X, best_n


def infer_towers(observations: np.ndarray, cams: list[Camera], params: VisionParams,
                 rngs, proposals: Proposals = Proposals(), block_size: float = 1.0) -> ChainResult:
    """Posterior samples of the towers behind C observations (C, V, res, res), one chain each, chain c
    drawing from rngs[c]."""
    col, row = pooled_offsets(params.pool)
    renderer = SilhouetteRenderer(cams, params.resolution, size=block_size, col_offset=col, row_offset=row)
    # BLAS on one thread: OpenBLAS splits a float32 GEMM (the blur) differently by its thread count, which
    # moves a likelihood in the 7th digit and so a chain's path (measured: 1 and 2 threads gave other
    # samples). Unpinned, a chain's numbers would follow the process (a Ray worker gets 1 thread, a
    # driver one per core) and the machine's core count.
    with threadpool_limits(limits=1, user_api="blas"):
        like = TowerLikelihood(renderer, observations, params.blur_sigma, params.pixel_sd, params.max_blocks)
        prior = params.prior()
        X0, n0 = initial_states(like, prior)
        return run_chains(like, X0, n0, params.steps, rngs, prior, proposals, burn_in=params.burn_in,
                          thin=params.thin, anneal_steps=min(params.anneal_steps, params.burn_in))


def infer_tower(views: list, cams: list[Camera], params: VisionParams, rng: np.random.Generator,
                proposals: Proposals = Proposals()) -> ChainResult:
    """One scene from its RGB views (a chain batch of one)."""
    obs = observation_from_rgb(views, params.resolution)
    if np.asarray(views[0]).shape[0] != params.pool * params.resolution:
        raise ObservationError(f"views are {np.asarray(views[0]).shape[0]} px: params.pool = {params.pool} "
                               f"expects {params.pool * params.resolution} px")
    return infer_towers(obs[None], cams, params, [rng], proposals)


def posterior_mean(result: ChainResult, c: int, n_blocks: int) -> np.ndarray | None:
    """Mean (n_blocks, 2) of chain c's samples that have n_blocks blocks (None if there are none)."""
    sel = result.n[c] == n_blocks
    return result.X[c, sel, :n_blocks].mean(0) if sel.any() else None


def posterior_n(result: ChainResult, c: int) -> int:
    """The most frequent number of blocks among chain c's samples."""
    return int(np.bincount(result.n[c]).argmax())
