"""The blocks world: towers of unit cubes, one per level, and their ground truth.

A tower is two float arrays `block_x`, `block_y` (metres, bottom block first, bottom block at the
origin); block i's centre is at height (i + 0.5) * size. Arrays of shape (..., n) are batches.
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np

from ipe import libm

PAPER_OFFSET_SD4 = 0.29  # the paper's sd for four blocks
# Bumped when sample_boundary_tower's rule changes, so that stored boundary sets are not reused across it
# (2: the critical offset points at a face of the block below; before, at a direction of the stimuli's
# camera range, most of them diagonal, where a visual instability of 4 is 0.28 m from each face, not 0.1)
BOUNDARY_RULE = 2
# Bumped when sample_barely_unstable_tower's rule changes (2: the stack above the critical level leans in
# steps of at most 0.4 m, so no block's centre overhangs the block below; before, one offset carried it
# all, and in most towers a block's own centre lay past the edge below: a pile that looks unstable)
BARELY_UNSTABLE_RULE = 2
LOOKS_STABLE = 0.4  # m: the most a block's centre lies from the centre of the block below, in a barely unstable tower


def sample_tower(rng: np.random.Generator, n_blocks: int, offset_sd: float) -> tuple[np.ndarray, np.ndarray]:
    """Each block's horizontal position ~ N(position of the block below, offset_sd^2) per axis."""
    steps = rng.normal(0.0, offset_sd, size=(2, n_blocks - 1))
    xy = np.concatenate([np.zeros((2, 1)), np.cumsum(steps, axis=1)], axis=1)
    return xy[0], xy[1]


def support_offsets(block_x: np.ndarray, block_y: np.ndarray) -> np.ndarray:
    """v[..., i, :] = centre of mass of blocks i+1..n-1 minus the centre of block i, for i = 0..n-2.

    Both the ground truth and visual instability are read off these vectors (equal masses)."""
    xy = np.stack([np.asarray(block_x, float), np.asarray(block_y, float)], axis=-1)  # (..., n, 2)
    n = xy.shape[-2]
    suffix_sum = np.cumsum(xy[..., ::-1, :], axis=-2)[..., ::-1, :]  # sum of blocks i..n-1
    counts = np.arange(n, 0, -1)[:, None]  # n - i blocks from i up
    com_from = suffix_sum / counts  # centre of mass of blocks i..n-1
    return com_from[..., 1:, :] - xy[..., :-1, :]


def is_stable(block_x, block_y, size: float = 1.0) -> np.ndarray | bool:
    """Centre-of-mass rule: stable iff, for every block, the centre of mass of it and all blocks above
    lies over the block below it (inside that block's square footprint)."""
    v = support_offsets(block_x, block_y)
    ok = np.all(np.abs(v) <= size / 2, axis=(-1, -2))
    return bool(ok) if np.ndim(ok) == 0 else ok


def visual_instability(block_x, block_y) -> np.ndarray | float:
    """Ten times the largest horizontal distance between a block's centre and the centre of mass of the
    blocks above it (Experiment 3's scale: 4 looks very unstable, 1 barely). The distance on the x-y
    plane, as the paper defines it: its scale of 0 to 5 holds towards a face (5 is the edge), and a
    stable tower whose offset points at a corner reaches 5 sqrt 2. The boundary sets' critical offsets
    point at a face (sample_boundary_tower), where the two readings agree."""
    d = np.linalg.norm(support_offsets(block_x, block_y), axis=-1).max(axis=-1) * 10.0
    return float(d) if np.ndim(d) == 0 else d


@lru_cache(maxsize=None)
def balanced_offset_sd(n_blocks: int, n_towers: int = 200_000, seed: int = 0) -> float:
    """The offset sd at which half of the n-block towers are stable, by bisection.

    The same standard-normal draws are scaled by every candidate sd (common random numbers), so the
    stable fraction is a deterministic, monotone step function of sd and bisection is exact."""
    if n_blocks < 2:
        raise ValueError(f"n_blocks: a tower needs at least 2 blocks to fall, got {n_blocks}")
    z = np.random.default_rng(seed).standard_normal((n_towers, 2, n_blocks - 1))
    cum = np.concatenate([np.zeros((n_towers, 2, 1)), np.cumsum(z, axis=2)], axis=2)

    def stable_fraction(sd: float) -> float:
        return float(is_stable(cum[:, 0] * sd, cum[:, 1] * sd).mean())

    lo, hi = 0.01, 2.0  # stable fraction is ~1 at lo and ~0 at hi
    for _ in range(20):  # (2.0 - 0.01) / 2^20: far below the 4 decimals kept
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if stable_fraction(mid) > 0.5 else (lo, mid)
    return round(0.5 * (lo + hi), 4)


def offset_sd_for(n_blocks: int, offset_sd4: float = PAPER_OFFSET_SD4) -> float:
    """The paper's 0.29 for four blocks, otherwise the computed sd that balances stable and unstable."""
    return offset_sd4 if n_blocks == 4 else balanced_offset_sd(n_blocks)


def sample_labelled_tower(rng, n_blocks: int, offset_sd: float, stable: bool, max_tries: int = 10_000):
    """Rejection-sample a tower with the wanted label (stratified sampling for balanced test sets)."""
    for _ in range(max_tries):
        bx, by = sample_tower(rng, n_blocks, offset_sd)
        if is_stable(bx, by) == stable:
            return bx, by
    raise RuntimeError(f"no {'stable' if stable else 'unstable'} tower in {max_tries} tries (offset_sd={offset_sd})")


def tower_from_support_offsets(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of `support_offsets`: the tower (bottom block at the origin) whose offsets are v (n-1, 2)."""
    v = np.asarray(v, float)
    n = v.shape[0] + 1
    xy = np.zeros((n, 2))
    above_sum = np.zeros(2)  # sum of the blocks above the current one, built top-down
    for i in range(n - 2, -1, -1):
        above_sum += xy[i + 1]
        xy[i] = above_sum / (n - 1 - i) - v[i]
    xy -= xy[0]
    return xy[:, 0].copy(), xy[:, 1].copy()


def sample_boundary_tower(rng, n_blocks: int, instability: float, size: float = 1.0):
    """A stable tower whose visual instability is exactly `instability` (Experiment 3).

    One level, chosen at random, carries the critical offset (length instability/10); the others get
    offsets of smaller length, so the maximum is the critical one. The critical offset points at one of
    the four faces of the block below (as the barely unstable towers' do), so that instability 4 is 0.1 m
    from that face's edge: "a pile with a visual instability value 4 looks very unstable" as the paper
    has it, which a diagonal offset of 0.4 m (0.28 m from each face) does not. Experiment 3's restricted
    camera sees it side-on from within 15 degrees of an end of the stimuli's azimuth range, a camera the
    CNNs were trained with. Returns (block_x, block_y, critical_direction_radians)."""
    d = instability / 10.0
    if not 0 < d <= size / 2:
        raise ValueError(f"instability: must be in (0, {5 * size:g}] for a stable tower, got {instability}")
    k = rng.integers(n_blocks - 1)
    angle = rng.integers(4) * np.pi / 2
    lengths = d * np.sqrt(rng.uniform(0.0, 0.9, size=n_blocks - 1))  # uniform over a disc inside radius d
    angles = rng.uniform(0.0, 2 * np.pi, size=n_blocks - 1)
    lengths[k], angles[k] = d, angle
    v = np.stack([lengths * libm.cos(angles), lengths * libm.sin(angles)], axis=1)
    bx, by = tower_from_support_offsets(v)
    return bx, by, float(angle)


def sample_barely_unstable_tower(rng, n_blocks: int, max_excess: float = 0.1, size: float = 1.0,
                                 max_tries: int = 10_000):
    """An unstable tower that looks stable (Experiment 3's test of the CNNs, "unstable but visually
    stable"): no block's centre is more than LOOKS_STABLE (0.4 m) from the centre of the block below, so
    none overhangs as a visual-instability-4 pile does, yet the blocks above one level, together, have
    their centre of mass 1 cm to max_excess past an edge of that level's block, and at that level only.
    So the critical level has at least two blocks above it (a lone block past an edge overhangs by its
    own centre): they lean one way in small steps whose sum tips the stack. Returns (block_x, block_y,
    critical_direction_radians), the direction being the face the stack leans past."""
    if n_blocks < 3:
        raise ValueError(f"n_blocks: a stack of two blocks over an edge needs at least 3 blocks, got {n_blocks}")
    for _ in range(max_tries):
        k = rng.integers(n_blocks - 2)  # the critical level: one with two or more blocks above
        m = n_blocks - 1 - k
        axis = rng.integers(4) * np.pi / 2
        target = size / 2 + rng.uniform(0.01, max_excess)
        steps = np.zeros((n_blocks - 1, 2))  # block j + 1's centre minus block j's, in the lean's frame
        lengths, angles = 0.15 * size * np.sqrt(rng.uniform(0.0, 1.0, k)), rng.uniform(0.0, 2 * np.pi, k)
        steps[:k] = np.stack([lengths * libm.cos(angles), lengths * libm.sin(angles)], axis=1)
        along = rng.uniform(0.2, 1.0, m)
        # block i above the critical one sits at the sum of the first i steps: the stack's centre of mass
        # is sum_j (m - j) along_j / m, scaled to the target
        steps[k:, 0] = along * target * m / (np.arange(m, 0, -1) @ along)
        steps[k:, 1] = rng.uniform(-0.1, 0.1, m) * size
        c, s_ = libm.cos(axis), libm.sin(axis)
        steps = steps @ np.array([[c, s_], [-s_, c]])
        if np.linalg.norm(steps, axis=1).max() > LOOKS_STABLE * size:
            continue
        xy = np.concatenate([np.zeros((1, 2)), np.cumsum(steps, axis=0)])
        past = (np.abs(support_offsets(xy[:, 0], xy[:, 1])) > size / 2).any(axis=1)
        if past.sum() == 1 and past[k]:
            return xy[:, 0].copy(), xy[:, 1].copy(), float(axis)
    raise RuntimeError(f"no barely unstable {n_blocks}-block tower in {max_tries} tries")

