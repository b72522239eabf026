"""The behavioural experiment's protocol as plain functions (Zhang et al. 2016, "Behavioral Experiments").

The test images are divided at random into groups of ten; each group gets four easy catch trials
(two clearly stable, two clearly unstable); a participant judges one group, in a random order of
their own; only participants who answer all four catch trials correctly count. Nothing here touches
a file, a socket or a database, so every rule is testable in microseconds.
"""
from __future__ import annotations

import re

import numpy as np

from ipe import libm
from ipe.camera import AZIMUTH_RANGE
from ipe.seeding import rng_for
from ipe.world import is_stable, tower_from_support_offsets, visual_instability

ANSWERS = ("fall", "stand")
# Ids from crowd-sourcing platforms (MTurk worker ids, Prolific ids) are letters and digits; '-' and
# '_' allow lab-made ids. Anything else is refused, never cleaned up.
PARTICIPANT_ID = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
CATCH_STABLE_MAX_VI = 0.5  # "clearly stable": every support offset under 5 cm
CATCH_UNSTABLE_MIN_OFFSET = 0.85  # "clearly unstable": the blocks above hang >= 35 cm past the edge below
# Bumped when the catch towers change (2: an unstable catch overhangs perpendicular to a stimulus azimuth,
# so the camera that sees it side-on is a stimulus camera; before, its direction was uniform and a third
# of them were seen from azimuths no stimulus has, against other walls: recognisable as catches)
CATCH_RULE = 2


class ProtocolError(ValueError):
    """A request the protocol refuses (HTTP 400); the message says why, for the participant or the operator."""


class SessionError(ProtocolError):
    """No such session, or not yours (HTTP 403)."""


class DuplicateError(ProtocolError):
    """Already done: an answered trial, a finished group, a group this participant did (HTTP 409)."""


class ClosedError(ProtocolError):
    """A session that may not go on: idle past the timeout (or, with no answer yet, past the store's
    START_HOLD_S) while others took its group's places (HTTP 410;
    the page forgets it and goes back to the start, where the id gets another group)."""


# ------------------------------------------------------------------ groups and catch trials

def make_groups(scene_ids, group_size: int, seed: int) -> list[list[str]]:
    """The scene ids shuffled (seeded by the root seed and nothing else) and cut into groups; a
    remainder forms one last, smaller group, so every image is judged."""
    ids = sorted(scene_ids)  # the input order (shard order, dataset order) must not matter
    if len(set(ids)) != len(ids):
        raise ProtocolError("scene ids must be unique across the experiment's datasets")
    if group_size < 1:
        raise ProtocolError(f"group_size: must be >= 1, got {group_size}")
    order = rng_for(seed, "human", "groups").permutation(len(ids))
    shuffled = [ids[i] for i in order]
    return [shuffled[a:a + group_size] for a in range(0, len(shuffled), group_size)]


def catch_id(group: int, k: int) -> str:
    return f"catch-{group:05d}-{k}"


def catch_tower(seed: int, group: int, k: int, stable: bool, n_blocks: int = 4, size: float = 1.0):
    """One easy tower, drawn from its own stream: (block_x, block_y, overhang direction in radians).

    Stable: every support offset shorter than 5 cm (visual instability < 0.5). Unstable: small offsets
    everywhere but one level, whose blocks above have their centre of mass 0.85-1.0 m off the centre
    of the block below, i.e. hanging 35-50 cm past its edge."""
    rng = rng_for(seed, "human", "catch", group, k)
    lengths = rng.uniform(0.0, CATCH_STABLE_MAX_VI / 10 * 0.9, size=n_blocks - 1)
    angles = rng.uniform(0.0, 2 * np.pi, size=n_blocks - 1)
    direction = float(angles[0])
    if not stable:
        level = int(rng.integers(0, n_blocks - 1))
        lengths[level] = rng.uniform(CATCH_UNSTABLE_MIN_OFFSET, 1.0)
        angles[level] = (rng.uniform(*AZIMUTH_RANGE) + rng.choice([-1.0, 1.0]) * np.pi / 2) % (2 * np.pi)
        direction = float(angles[level])
    v = np.stack([lengths * libm.cos(angles), lengths * libm.sin(angles)], axis=1)
    bx, by = tower_from_support_offsets(v * size)
    if bool(is_stable(bx, by, size)) != stable:  # by construction; checked because the trial's key depends on it
        raise AssertionError(f"catch tower {group}/{k} is not {'stable' if stable else 'unstable'}")
    return bx, by, direction


def catch_plan(n_groups: int, per_kind: int) -> list[tuple[str, int, int, bool]]:
    """(catch id, group, k, stable) for every catch trial: k < per_kind stable, the rest unstable."""
    return [(catch_id(g, k), g, k, k < per_kind) for g in range(n_groups) for k in range(2 * per_kind)]


def is_clear_catch(block_x, block_y, stable: bool) -> bool:
    """The geometric test every catch tower passes (used by the tests and as a guard)."""
    if stable:
        return bool(is_stable(block_x, block_y)) and visual_instability(block_x, block_y) < CATCH_STABLE_MAX_VI
    return (not is_stable(block_x, block_y)) and visual_instability(block_x, block_y) >= CATCH_UNSTABLE_MIN_OFFSET * 10


# ------------------------------------------------------------------ a participant's session

def trial_order(group_scenes, group_catches, session_seed: int) -> list[str]:
    """The group's images and catch trials in a random order of this participant's own."""
    items = list(group_scenes) + list(group_catches)
    perm = np.random.default_rng(session_seed).permutation(len(items))
    return [items[i] for i in perm]


def validate_participant_id(value) -> str:
    """The id in upper case: platforms' ids are case-insensitive (MTurk's are upper case, Prolific's
    lower-case hex), so 'a1b2' and 'A1B2' are one participant, who never gets a group twice."""
    if not isinstance(value, str) or not PARTICIPANT_ID.fullmatch(value.strip()):
        raise ProtocolError("participant id: 1 to 64 letters, digits, '-' or '_' (as your platform gave it)")
    return value.strip().upper()


def validate_answer(value) -> str:
    if value not in ANSWERS:
        raise ProtocolError(f"answer: must be one of {', '.join(ANSWERS)}, got {value!r}")
    return value


def validate_position(value, expected: int, n_trials: int) -> int:
    """Trials are answered in order, each once: the position must be the next unanswered one."""
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value < n_trials:
        raise ProtocolError(f"position: must be an integer in 0..{n_trials - 1}, got {value!r}")
    if value < expected:
        raise DuplicateError(f"trial {value} was already answered; answers cannot be changed")
    if value > expected:
        raise ProtocolError(f"trial {value} comes after trial {expected}, which is not answered yet")
    return value


def validate_rt(value) -> int | None:
    """Response time in ms as the page measured it: recorded, never trusted for anything."""
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 <= value <= 86_400_000:
        raise ProtocolError(f"rt_ms: must be a number of milliseconds in 0..86400000, got {value!r}")
    return int(value)


def exclusion_reason(order, answers: dict[int, str], catch_truth: dict[str, bool]) -> str | None:
    """Why a session does not count (None: it counts). `answers` maps position -> answer; catch_truth
    maps catch id -> stable."""
    if len(answers) < len(order):
        return f"unfinished: {len(answers)} of {len(order)} trials answered"
    missed = [tid for pos, tid in enumerate(order)
              if tid in catch_truth and answers[pos] != ("stand" if catch_truth[tid] else "fall")]
    if missed:
        n_catch = sum(tid in catch_truth for tid in order)
        return f"catch trials failed: {len(missed)} of {n_catch} wrong ({', '.join(missed)})"
    return None


# ------------------------------------------------------------------ assignment and export

def pick_group(valid_done: list[int], in_progress: list[int], wanted: int, taken=()) -> int | None:
    """The least-complete group whose valid responses plus sessions under way are still short of
    `wanted` (so a burst of arrivals spreads over groups, and no group collects more than `wanted`
    while its sessions finish); ties go to the lowest index. `taken`: groups this participant already
    did, never offered again. None: nothing open for this participant now."""
    best, best_load = None, None
    for g, (done, busy) in enumerate(zip(valid_done, in_progress)):
        load = done + busy
        if load >= wanted or g in taken:
            continue
        if best_load is None or load < best_load:
            best, best_load = g, load
    return best


def count_responses(scene_ids, sessions) -> list[tuple[str, int, int]]:
    """(scene_id, n_responses, n_fall) for every scene, counting only valid sessions. `sessions`:
    (order, answers by position, exclusion reason or None). Scenes nobody judged get 0, 0."""
    n = {s: 0 for s in scene_ids}
    falls = {s: 0 for s in scene_ids}
    for order, answers, reason in sessions:
        if reason is not None:
            continue
        for pos, tid in enumerate(order):
            if tid in n:
                n[tid] += 1
                falls[tid] += answers[pos] == "fall"
    return [(s, n[s], falls[s]) for s in scene_ids]
