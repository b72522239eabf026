"""The centre-of-mass rule (ipe.world.is_stable) against pybullet at sigma=0, phi=0."""
import numpy as np
import pytest

from ipe.physics import PhysicsParams, simulate_falls
from ipe.seeding import rng_for
from ipe.world import is_stable, offset_sd_for, sample_tower

PARAMS = PhysicsParams()


def falls(bx, by) -> bool:
    return bool(simulate_falls([(np.asarray(bx, float), np.asarray(by, float))], 0.0, 0.0, 1, ("gt",), PARAMS)
                ["falls"][0])


@pytest.mark.parametrize("n_blocks, n_towers", [(4, 240), (3, 40), (5, 40)])
def test_rule_agrees_with_simulation_on_random_towers(n_blocks, n_towers):
    rng = rng_for(2016, "test_ground_truth_physics", n_blocks)
    towers = [sample_tower(rng, n_blocks, offset_sd_for(n_blocks)) for _ in range(n_towers)]
    rule = np.array([is_stable(bx, by) for bx, by in towers])
    sim = np.array([not falls(bx, by) for bx, by in towers])
    assert 0.3 < rule.mean() < 0.7  # both kinds present, so agreement is not trivially one-sided
    # Disagreements are towers within millimetres of the rule's boundary (Bullet's resting contacts creep).
    assert (rule == sim).mean() >= 0.98, f"agreement {(rule == sim).mean():.3f}"


# Counter-balanced: block 1's centre lies beyond the edge of block 0 (x > 0.5), yet the centre of mass of
# the blocks above block 0 is over it. (The brief's [0, 0.7, 0.2] puts block 2's centre exactly on block
# 1's edge, the rule's boundary; these keep a 25 mm margin.)
COUNTER_BALANCED = [([0, 0.7, 0.25], [0, 0, 0]),
                    ([0, 0.65, 0.3], [0, 0, 0]),
                    ([0, 0.6, 0.45, 0.15], [0, 0, 0, 0]),
                    ([0, 0, 0.45, 0.1], [0, 0.62, 0.2, 0.3])]  # in y, with a straight base


@pytest.mark.parametrize("bx, by", COUNTER_BALANCED)
def test_counter_balanced_towers_stand(bx, by):
    assert np.max(np.abs(np.diff(np.stack([bx, by]), axis=1))) > 0.5  # some block overhangs the one below
    assert is_stable(np.array(bx, float), np.array(by, float))
    assert not falls(bx, by)


@pytest.mark.parametrize("bx, by", [([0, 0.45, 0.9], [0, 0, 0]),   # top pair's centre of mass beyond the edge
                                    ([0, 0.7, 0.05], [0, 0, 0]),   # the counter-weight beyond the edge of its support
                                    ([0, 0.1, 0.2, 0.3, 1.0], [0] * 5)])
def test_hand_built_unstable_towers_fall(bx, by):
    assert not is_stable(np.array(bx, float), np.array(by, float))
    assert falls(bx, by)
