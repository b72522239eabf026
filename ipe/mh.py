"""Reversible-jump Metropolis-Hastings over towers, many independent chains advanced together.

A state is a tower of n unit cubes, one per level, the bottom block fixed at the origin: positions
X (M, 2) of which the first n rows exist (M = max_blocks). Moves:

  move_block  one block k >= 1 moves by a Gaussian step (symmetric)
  move_above  block k >= 1 and every block above it move by one common step (symmetric)
  birth       a new top block at x_top + u, u ~ N(0, birth_sd^2 I)
  death       the top block is removed (the reverse of birth)

Acceptance of birth n -> n+1 (Green 1995; the map (X, u) -> X' has Jacobian 1):
  alpha = L'/L * p(X')/p(X) * P(death | n+1) / (P(birth | n) * q(u))
and of death its inverse. The move-type probabilities depend on n at the boundary counts (no birth
at max_blocks, no death at min_blocks, their mass going to the other dimension move), and they
enter the ratio explicitly. The step sizes of the symmetric moves are drawn from a fixed mixture
(a mixture of symmetric kernels is symmetric), so the chain both explores and refines.

Chains are independent: every chain draws its own move, and the likelihood is evaluated for all
chains' proposals in one batched call, which is where vectorisation pays (one render batch).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

MOVES = ("move_block", "move_above", "birth", "death")
LOG_2PI = float(np.log(2 * np.pi))


@dataclass(frozen=True)
class TowerPrior:
    """Offsets from the block below ~ N(0, offset_sd^2) per axis (the generative model); n uniform."""
    offset_sd: float = 0.3
    min_blocks: int = 2
    max_blocks: int = 6

    def __post_init__(self):
        if not 1 <= self.min_blocks <= self.max_blocks:
            raise ValueError(f"min_blocks ({self.min_blocks}) and max_blocks ({self.max_blocks}): need "
                             "1 <= min_blocks <= max_blocks")
        if self.offset_sd <= 0:
            raise ValueError(f"offset_sd: must be > 0, got {self.offset_sd}")

    def log_density(self, X: np.ndarray, n: np.ndarray) -> np.ndarray:
        """log p(X, n) for X (C, M, 2), n (C,); rows >= n are ignored."""
        d = X[:, 1:, :] - X[:, :-1, :]  # (C, M-1, 2) offsets of blocks 1..M-1
        exists = np.arange(1, X.shape[1])[None, :] < n[:, None]
        sq = (d ** 2).sum(-1) / self.offset_sd ** 2 + 2 * (LOG_2PI + 2 * np.log(self.offset_sd))
        return -0.5 * np.where(exists, sq, 0.0).sum(-1) - np.log(self.max_blocks - self.min_blocks + 1)


@dataclass(frozen=True)
class Proposals:
    move_sd: tuple = (0.01, 0.04, 0.15)  # mixture of step sizes (m) for move_block
    above_sd: tuple = (0.01, 0.04, 0.15)  # and for move_above
    birth_sd: float | None = None  # new block's offset sd; None = the prior's (birth from the prior)
    weights: tuple = (0.45, 0.35, 0.2)  # move_block, move_above, birth-or-death

    def type_probs(self, prior: TowerPrior) -> np.ndarray:
        """P(move type | n) as a table (max_blocks + 1, 4), rows indexed by n."""
        w = np.asarray(self.weights, float)
        if w.shape != (3,) or (w < 0).any() or w.sum() <= 0:
            raise ValueError(f"weights: three non-negative numbers, not all 0, got {self.weights}")
        w = w / w.sum()
        table = np.zeros((prior.max_blocks + 1, 4))
        for n in range(prior.min_blocks, prior.max_blocks + 1):
            can_birth, can_death = n < prior.max_blocks, n > prior.min_blocks
            row = np.array([w[0], w[1], 0.0, 0.0])
            if can_birth and can_death:
                row[2] = row[3] = w[2] / 2
            elif can_birth:
                row[2] = w[2]
            elif can_death:
                row[3] = w[2]
            table[n] = row / row.sum()
        return table


@dataclass
class ChainResult:
    """Per chain c: kept samples X (C, S, M, 2), n (C, S), log-likelihood (C, S); the MAP state over
    the whole run; proposals and acceptances per move type (C, 4), ordered as MOVES."""
    X: np.ndarray
    n: np.ndarray
    log_likelihood: np.ndarray
    map_X: np.ndarray
    map_n: np.ndarray
    map_log_posterior: np.ndarray
    proposed: np.ndarray
    accepted: np.ndarray
    sample_steps: np.ndarray = field(default_factory=lambda: np.zeros(0, int))

    def acceptance_rates(self) -> np.ndarray:
        with np.errstate(invalid="ignore", divide="ignore"):
            return self.accepted / self.proposed  # nan where a move was never proposed


def _log_normal2(u: np.ndarray, sd: float) -> np.ndarray:
    return -0.5 * (u ** 2).sum(-1) / sd ** 2 - (LOG_2PI + 2 * np.log(sd))


class _Draws:
    """Each chain's random numbers from its own generator, drawn in blocks of steps (few calls), so a
    chain's path does not depend on which other chains share its batch."""

    def __init__(self, rngs, block: int = 256):
        self.rngs, self.block, self.t = rngs, block, block

    def next(self):
        if self.t == self.block:
            self.u = np.stack([r.random((self.block, 5)) for r in self.rngs], axis=1)  # (T, C, 5)
            self.z = np.stack([r.standard_normal((self.block, 2)) for r in self.rngs], axis=1)
            self.t = 0
        self.t += 1
        return self.u[self.t - 1], self.z[self.t - 1]


def run_chains(log_likelihood, X0, n0, steps: int, rngs, prior: TowerPrior,
               proposals: Proposals = Proposals(), burn_in: int = 0, thin: int = 1,
               anneal_steps: int = 0) -> ChainResult:
    """Advance C chains `steps` times, chain c drawing from rngs[c] (a list of C Generators).
    log_likelihood(X (C, M, 2), n (C,)) -> (C,) must ignore rows >= n.

    Samples are the states after steps burn_in, burn_in + thin, ...; with anneal_steps > 0 the
    likelihood is tempered by beta rising linearly from 0.05 to 1 over those first steps (which must
    lie within the burn-in), so the kept samples are from the posterior itself."""
    if anneal_steps > burn_in:
        raise ValueError(f"anneal_steps ({anneal_steps}) must be <= burn_in ({burn_in})")
    if not 0 <= burn_in < steps or thin < 1:
        raise ValueError(f"need 0 <= burn_in ({burn_in}) < steps ({steps}) and thin ({thin}) >= 1")
    M = prior.max_blocks
    X = np.zeros((len(n0), M, 2))
    X0 = np.asarray(X0, float)
    X[:, : X0.shape[1]] = X0[:, :M]
    n = np.asarray(n0, int).copy()
    if (n < prior.min_blocks).any() or (n > prior.max_blocks).any():
        raise ValueError(f"n0: every start must have {prior.min_blocks}..{prior.max_blocks} blocks")
    X[:, 0] = 0.0
    X[np.arange(M)[None, :] >= n[:, None]] = 0.0
    C = len(n)
    if len(rngs) != C:
        raise ValueError(f"rngs: need one generator per chain ({C}), got {len(rngs)}")
    draws = _Draws(rngs)
    probs = proposals.type_probs(prior)
    log_probs = np.log(np.where(probs > 0, probs, 1.0))  # only read where the move is possible
    cum = np.cumsum(probs, axis=1)
    # the last move type possible at each n: rounding can leave cum's last step a hair under 1, and a u
    # above it must not pick a move of probability 0 (a death at min_blocks)
    last_move = np.where(probs > 0, np.arange(4), 0).max(axis=1)
    birth_sd = prior.offset_sd if proposals.birth_sd is None else proposals.birth_sd
    move_sd, above_sd = np.asarray(proposals.move_sd, float), np.asarray(proposals.above_sd, float)
    if not birth_sd > 0:
        raise ValueError(f"proposals.birth_sd: must be > 0 (or None: the prior's), got {proposals.birth_sd!r}")
    if move_sd.shape != above_sd.shape or move_sd.ndim != 1 or not len(move_sd):
        raise ValueError(f"proposals: move_sd and above_sd must be equally long mixtures of step sizes, got "
                         f"{proposals.move_sd} and {proposals.above_sd}")
    levels = np.arange(M)[None, :]
    ci = np.arange(C)

    # a likelihood may cache the current states (re-rendering only what a proposal changes): it is
    # told which chains accepted
    accept = getattr(log_likelihood, "accept", None)
    ll = np.asarray(log_likelihood(X, n), float)
    if accept is not None:
        accept(np.ones(C, bool))
    lp = prior.log_density(X, n)
    keep = np.arange(burn_in, steps, thin)
    S = len(keep)
    out_X, out_n, out_ll = np.zeros((C, S, M, 2)), np.zeros((C, S), int), np.zeros((C, S))
    map_X, map_n, map_lp = X.copy(), n.copy(), ll + lp
    proposed, accepted = np.zeros((C, 4), int), np.zeros((C, 4), int)
    j = 0
    for t in range(steps):
        beta = 0.05 + 0.95 * t / anneal_steps if t < anneal_steps else 1.0
        u, z = draws.next()
        move = np.minimum((u[:, 0, None] >= cum[n]).sum(1), last_move[n])  # move type per chain
        k = 1 + np.floor(u[:, 1] * (n - 1)).astype(int)  # a movable block (n >= 2)
        pick = np.minimum((u[:, 2] * len(move_sd)).astype(int), len(move_sd) - 1)
        log_u = np.log(u[:, 3])

        Xp, np_ = X.copy(), n.copy()
        log_q = np.zeros(C)
        m0 = (move == 0) & (n >= 2)
        Xp[ci[m0], k[m0]] += z[m0] * move_sd[pick[m0], None]
        m1 = (move == 1) & (n >= 2)
        shift = (levels >= k[:, None]) & (levels < n[:, None]) & m1[:, None]
        Xp += shift[..., None] * (z * above_sd[pick, None])[:, None, :]
        m2 = move == 2
        if m2.any():
            c2 = ci[m2]
            u = z[m2] * birth_sd
            Xp[c2, n[m2]] = X[c2, n[m2] - 1] + u
            np_[m2] = n[m2] + 1
            log_q[m2] = log_probs[n[m2] + 1, 3] - log_probs[n[m2], 2] - _log_normal2(u, birth_sd)
        m3 = move == 3
        if m3.any():
            c3 = ci[m3]
            u = X[c3, n[m3] - 1] - X[c3, n[m3] - 2]
            Xp[c3, n[m3] - 1] = 0.0
            np_[m3] = n[m3] - 1
            log_q[m3] = log_probs[n[m3] - 1, 2] + _log_normal2(u, birth_sd) - log_probs[n[m3], 3]

        llp = np.asarray(log_likelihood(Xp, np_), float)
        lpp = prior.log_density(Xp, np_)
        acc = log_u < beta * (llp - ll) + (lpp - lp) + log_q
        if accept is not None:
            accept(acc)
        proposed[ci, move] += 1
        accepted[ci[acc], move[acc]] += 1
        X[acc], n[acc], ll[acc], lp[acc] = Xp[acc], np_[acc], llp[acc], lpp[acc]
        better = ll + lp > map_lp
        map_X[better], map_n[better], map_lp[better] = X[better], n[better], (ll + lp)[better]
        if j < S and t == keep[j]:
            out_X[:, j], out_n[:, j], out_ll[:, j] = X, n, ll
            j += 1
    return ChainResult(out_X, out_n, out_ll, map_X, map_n, map_lp, proposed, accepted, keep)
