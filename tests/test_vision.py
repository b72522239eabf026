"""The IPE's Bayesian vision: silhouettes against TinyRenderer, MH against exact posteriors, recovery
of real rendered towers, bad inputs, and the Ray chunk task."""
from __future__ import annotations

import numpy as np
import pytest

from ipe.camera import fixed_views
from ipe.mh import MOVES, Proposals, TowerPrior, run_chains
from ipe.render import TowerRenderer, encode_png
from ipe.silhouette import SilhouetteRenderer, pooled_offsets, tower_masks
from ipe.vision import (ObservationError, TowerLikelihood, VisionParams, block_mask_from_rgb, infer_towers,
                        observation_from_rgb, posterior_mean, posterior_n)
from ipe.world import offset_sd_for, sample_labelled_tower, sample_tower

CAMS = fixed_views(45.0)


@pytest.fixture(scope="module")
def renderer():
    with TowerRenderer() as r:
        yield r


def iou(a, b):
    return (a & b).sum() / max(1, (a | b).sum())


def rngs(n, tag):
    return [np.random.default_rng([tag, i]) for i in range(n)]


# ------------------------------------------------------------------ observation model

def test_silhouette_matches_tinyrenderer(renderer):
    rng = np.random.default_rng(7)
    for W in (64, 128):
        sil = SilhouetteRenderer(CAMS, W)
        worst_seg, worst_rgb = 1.0, 1.0
        for _ in range(12):
            bx, by = sample_tower(rng, int(rng.integers(2, 7)), 0.3)
            masks = tower_masks(sil, bx, by)
            for v, cam in enumerate(CAMS):
                rgb, seg = renderer.render(bx, by, cam, W, segmentation=True)
                worst_seg = min(worst_seg, iou(masks[v], seg))
                worst_rgb = min(worst_rgb, iou(masks[v], block_mask_from_rgb(rgb)))
        assert worst_seg >= 0.99 and worst_rgb >= 0.99, (W, worst_seg, worst_rgb)


def test_rgb_mask_is_the_segmentation_mask(renderer):
    bx, by = sample_tower(np.random.default_rng(3), 5, 0.3)
    rgb, seg = renderer.render(bx, by, CAMS[1], 128, segmentation=True)
    assert seg.sum() > 300
    np.testing.assert_array_equal(block_mask_from_rgb(rgb), seg)


def test_pooled_observation_is_centred_on_the_hypothesis_pixels(renderer):
    """A 128-px stimulus pooled to 64 px and the 64-px hypothesis sampled at the pooled pixels'
    centres have the same mass and, averaged over towers and views, the same centroid (a single
    binary mask's centroid jumps by whole rows); TinyRenderer's own 64-px sample points are biased
    by a quarter pixel on both axes, which this test detects."""
    rng = np.random.default_rng(11)
    assert pooled_offsets(2) == (0.25, 0.75) and pooled_offsets(1) == (0.0, 1.0)
    pooled, tiny = SilhouetteRenderer(CAMS, 64, 1.0, *pooled_offsets(2)), SilhouetteRenderer(CAMS, 64)
    grid = np.mgrid[0:64, 0:64]
    centroid = lambda m: (grid * m).sum((1, 2)) / m.sum()
    shift, mass = {"pooled": [], "tiny": []}, []
    for _ in range(15):
        bx, by = sample_tower(rng, 4, 0.29)
        obs = observation_from_rgb([renderer.render(bx, by, c, 128) for c in CAMS], 64)
        for name, sil in (("pooled", pooled), ("tiny", tiny)):
            masks = tower_masks(sil, bx, by)
            for v in range(3):
                shift[name].append(centroid(obs[v]) - centroid(masks[v]))
                if name == "pooled":
                    mass.append(obs[v].sum() / masks[v].sum() - 1)
    assert np.abs(mass).max() < 0.06 and abs(np.mean(mass)) < 0.01
    assert np.abs(np.mean(shift["pooled"], 0)).max() < 0.1, np.mean(shift["pooled"], 0)
    assert np.abs(np.mean(shift["tiny"], 0)).min() > 0.15, np.mean(shift["tiny"], 0)


def test_incremental_likelihood_equals_rendering_from_scratch(renderer):
    """The cached likelihood (re-rendering only changed blocks, told which chains accepted) gives
    the from-scratch value for every proposal of a real run, including births and deaths."""
    rng = np.random.default_rng(4)
    towers = [sample_tower(rng, n, 0.3) for n in (2, 3, 4, 5, 6, 4)]
    like = TowerLikelihood(SilhouetteRenderer(CAMS, 64, 1.0, *pooled_offsets(2)), _observe(renderer, towers, 64),
                           2.0, 0.05, 6)
    worst, outside = [], []

    class Checked:
        def __call__(self, X, n):
            a, b = like(X, n), like.full(X, n)
            worst.append(np.abs(a - b).max())
            # every pixel of every hypothesis lies inside its chain's crop
            masks = like.renderer.render(X[..., 0], X[..., 1], n)
            exists = np.arange(X.shape[1])[None, :] < n[:, None]
            boxes = np.zeros(X.shape[:2] + (len(CAMS), 4), int)
            boxes[np.nonzero(exists)] = like.renderer.boxes
            for c, (r0, r1, c0, c1) in enumerate(zip(*like._extents(boxes, exists))):
                inside = np.zeros(masks.shape[1:], bool)
                inside[:, r0:r1, c0:c1] = True
                outside.append(int((masks[c] & ~inside).sum()))
            return a

        def accept(self, acc):
            like.accept(acc)

    res = run_chains(Checked(), np.zeros((6, 6, 2)), np.full(6, 3), 300, rngs(6, 2), PRIOR, Proposals(),
                     burn_in=100, thin=10, anneal_steps=100)
    assert max(worst) == 0.0  # the same crops and sums: exactly
    assert max(outside) == 0
    assert res.accepted[:, MOVES.index("birth")].sum() + res.accepted[:, MOVES.index("death")].sum() > 0


def test_a_blocks_mask_does_not_depend_on_the_window_it_is_rendered_in():
    """Blocks whose box edge lies within 1e-7 px of a pixel row, rendered alone and beside a tower that
    makes the batch's window side S twice as large: the same mask. Before, the float32 ray test could
    pass a pixel just outside the box, kept by a large window and cut by a tight one (40 of these 100)."""
    R = SilhouetteRenderer(CAMS, 64, 1.0, *pooled_offsets(2))
    rng = np.random.default_rng(1)
    for _ in range(100):
        y, v = rng.normal(0, 0.4), int(rng.integers(0, 3))

        def top(x):  # the box's top edge, in pixel rows
            return R._pixel_boxes(np.array([x]), np.array([y]), np.array([0]))[2][0, v] - R.row_offset
        x0 = rng.normal(0, 0.4)
        target = np.floor(top(x0)) + 1e-7 * rng.random()
        lo, hi = x0 - 1.0, x0 + 1.0
        for _ in range(60):  # bisection: the edge just past a row
            mid = (lo + hi) / 2
            lo, hi = (mid, hi) if (top(mid) > target) == (top(lo) > target) else (lo, mid)
        X = np.zeros((2, 6, 2))
        X[0, 0], X[1, 5] = ((lo + hi) / 2, y), (4.0, 4.0)  # the second: a big box at level 5
        alone = R.render(X[:1, :, 0], X[:1, :, 1], np.array([1]))[0]
        beside = R.render(X[..., 0], X[..., 1], np.array([1, 6]))[0]
        assert np.array_equal(alone, beside)


def test_a_chain_does_not_depend_on_the_chains_beside_it(renderer):
    """A scene's chain gives bit-identical samples and log-likelihoods whether it runs alone, in a
    batch, or in another order within a batch: so a chunk's size and composition (vision.scenes_per_task,
    the data set's size) change no posterior. Before, a batch shared one blur crop, and float32 rounding
    moved every log-likelihood by ~1e-4."""
    rng = np.random.default_rng(12)
    towers = [sample_tower(rng, n, 0.3) for n in (4, 2, 5, 3, 6)]
    obs = _observe(renderer, towers)
    params = VisionParams(steps=300, burn_in=50, thin=10)

    def run(order):
        res = infer_towers(obs[order], CAMS, params, [np.random.default_rng([21, i]) for i in order])
        return {i: (res.X[c], res.n[c], res.log_likelihood[c]) for c, i in enumerate(order)}

    batch, reverse = run([0, 1, 2, 3, 4]), run([4, 3, 2, 1, 0])
    pairs = run([1, 3]) | run([4, 0, 2])
    for i in range(len(towers)):
        alone = run([i])[i]
        for other in (batch[i], reverse[i], pairs[i]):
            assert all(np.array_equal(a, b) for a, b in zip(alone, other)), f"chain {i}"


# ------------------------------------------------------------------ MH against exact posteriors

PRIOR = TowerPrior(0.3, 2, 6)
T = 0.4  # likelihood sd of the Gaussian test model
Y = np.array([[0, 0], [0.1, 0.0], [0.3, -0.1], [0.2, 0.2], [0.5, 0.1], [0.9, -0.4]])


def gaussian_loglik(X, n):
    """Block i >= 1, if it exists, is observed at Y[i] with N(0, T^2) noise per axis (unnormalised)."""
    exists = np.arange(X.shape[1])[None, :] < n[:, None]
    exists[:, 0] = False
    return -0.5 * np.where(exists, ((X - Y[None, : X.shape[1]]) ** 2).sum(-1), 0.0).sum(1) / T ** 2


def exact_posterior(prior):
    """p(n | y) and, per n, the posterior mean and variance of blocks 1..n-1: a linear-Gaussian model
    (random-walk prior, cov sd^2 min(i, j)), so everything is closed form."""
    ns = np.arange(prior.min_blocks, prior.max_blocks + 1)
    log_z, mean, var = [], {}, {}
    for n in ns:
        m = n - 1
        i = np.arange(1, m + 1)
        S = prior.offset_sd ** 2 * np.minimum(i[:, None], i[None, :])
        A = S + T ** 2 * np.eye(m)
        lz, mu = 0.0, []
        for a in range(2):
            y = Y[1:n, a]
            lz += m / 2 * np.log(2 * np.pi * T ** 2) - 0.5 * np.linalg.slogdet(2 * np.pi * A)[1] \
                - 0.5 * y @ np.linalg.solve(A, y)
            mu.append(S @ np.linalg.solve(A, y))
        log_z.append(lz)
        mean[n] = np.stack(mu, 1)
        var[n] = np.diag(S - S @ np.linalg.solve(A, S))
    p = np.exp(np.array(log_z) - max(log_z))
    return ns, p / p.sum(), mean, var


def run_gaussian(prior, proposals, chains=200, steps=3000, n0=2):
    X0 = np.zeros((chains, prior.max_blocks, 2))
    return run_chains(gaussian_loglik, X0, np.full(chains, n0), steps, rngs(chains, steps), prior, proposals,
                      burn_in=500, thin=5)


@pytest.mark.parametrize("proposals", [Proposals(), Proposals(birth_sd=0.6, weights=(0.2, 0.2, 0.6))],
                         ids=["birth-from-prior", "birth-wider-than-prior"])
def test_reversible_jump_matches_exact_posterior(proposals):
    """All four moves: the histogram of n (boundary move probabilities and the birth density enter
    it) and each n's posterior mean match the closed form. Omitting the boundary factor
    P(death|3)/P(birth|2) = 1/2 moves p(n=2) by ~0.1, far beyond the tolerance."""
    res = run_gaussian(PRIOR, proposals)
    ns, p, mean, _ = exact_posterior(PRIOR)
    hist = np.array([(res.n == k).mean() for k in ns])
    np.testing.assert_allclose(hist, p, atol=0.02)
    for k in ns[:3]:  # the well-populated ones
        sel = res.n == k
        np.testing.assert_allclose(res.X[sel][:, 1:k].mean(0), mean[k], atol=0.03)
    assert (res.proposed.sum(0) > 0).all()  # every one of the four moves was proposed


@pytest.mark.parametrize("weights", [(1, 0, 0), (0, 1, 0)], ids=["move_block", "move_above"])
def test_each_fixed_dimension_move_alone_matches_exact_posterior(weights):
    prior = TowerPrior(0.3, 4, 4)
    res = run_gaussian(prior, Proposals(weights=weights), n0=4)
    _, _, mean, var = exact_posterior(prior)
    assert (res.n == 4).all()
    used = MOVES.index("move_block" if weights[0] else "move_above")
    assert res.proposed[:, used].sum() == res.proposed.sum()
    X = res.X[:, :, 1:4]  # (C, S, 3, 2)
    np.testing.assert_allclose(X.mean((0, 1)), mean[4], atol=0.02)
    np.testing.assert_allclose(X.var((0, 1)), np.repeat(var[4][:, None], 2, 1), rtol=0.1)


def test_prior_only_gives_uniform_n_and_prior_offsets():
    """Zero likelihood: the chain must sample the prior itself (uniform n, N(0, sd^2) offsets)."""
    res = run_chains(lambda X, n: np.zeros(len(n)), np.zeros((200, 6, 2)), np.full(200, 6), 2000,
                     rngs(200, 1), PRIOR, Proposals(), burn_in=300, thin=5)
    hist = np.bincount(res.n.ravel(), minlength=7)[2:] / res.n.size
    np.testing.assert_allclose(hist, 0.2, atol=0.02)
    sel = res.n >= 3
    np.testing.assert_allclose(res.X[sel][:, 2].std(0), 0.3 * np.sqrt(2), rtol=0.06)


# ------------------------------------------------------------------ the vision on real renders

FAST = VisionParams(steps=1500, burn_in=600, thin=15, anneal_steps=300)


def _observe(renderer, towers, resolution=128):
    """The three 128-px views of each tower (the stimuli's view_size), at the working resolution."""
    return np.stack([observation_from_rgb([renderer.render(bx, by, c, 128) for c in CAMS], resolution)
                     for bx, by in towers])


def test_recovers_known_towers_and_their_block_counts(renderer):
    """4-block test-like towers and 3- and 5-block transfer-like towers: the number of blocks and
    the positions (posterior mean within 3 cm for every block, a third of a 64-px pixel) come back
    from the renders. (With the views pooled to 64 px, a 0/1 hypothesis against pooled coverage put
    blocks up to 6 cm off, and this test allowed 10.)"""
    rng = np.random.default_rng(2016)
    towers = [sample_labelled_tower(rng, n, offset_sd_for(n), bool(i % 2)) for i, n in enumerate((4, 4, 3, 5))]
    res = infer_towers(_observe(renderer, towers), CAMS, FAST, rngs(len(towers), 5))
    for c, (bx, by) in enumerate(towers):
        assert posterior_n(res, c) == len(bx), (c, res.n[c])
        m = posterior_mean(res, c, len(bx))
        err = np.hypot(m[:, 0] - bx, m[:, 1] - by)
        assert err.max() < 0.03, (c, err)
    rates = res.acceptance_rates()
    assert np.all(rates[:, :2] > 0.01)  # the refining moves do move


def test_the_true_tower_is_the_likelihoods_peak(renderer):
    """At the views' own resolution a hypothesis is drawn as the observation is: the true tower scores
    the best possible log-likelihood, 0 (to float32 rounding), so the posterior's mode is the truth,
    not a few cm beside it."""
    rng = np.random.default_rng(31)
    towers = [sample_labelled_tower(rng, n, offset_sd_for(n), bool(i % 2)) for i, n in enumerate((4, 4, 3, 5, 6))]
    like = TowerLikelihood(SilhouetteRenderer(CAMS, 128), _observe(renderer, towers), 2.0, FAST.pixel_sd, 6)
    X, n = np.zeros((len(towers), 6, 2)), np.array([len(bx) for bx, _ in towers])
    for c, (bx, by) in enumerate(towers):
        X[c, :len(bx), 0], X[c, :len(bx), 1] = bx, by
    truth = like.full(X, n)
    assert np.all(truth > -1e-3), truth
    nudged = X.copy()
    nudged[:, 1:, 0] += 0.02  # 2 cm off: clearly worse
    assert np.all(like.full(nudged, n) < -1.0)


def test_birth_and_death_find_the_number_of_blocks_from_a_wrong_start(renderer):
    """The reversible-jump moves themselves infer n: chains started at 2 and at 6 blocks (not at
    the best-fitting stack) end on the true 5 and 3."""
    rng = np.random.default_rng(8)
    towers = [sample_labelled_tower(rng, 5, offset_sd_for(5), True), sample_labelled_tower(rng, 3, offset_sd_for(3), False)]
    obs = _observe(renderer, towers)
    like = TowerLikelihood(SilhouetteRenderer(CAMS, 128), np.concatenate([obs, obs]), 2.0, FAST.pixel_sd, 6)
    res = run_chains(like, np.zeros((4, 6, 2)), np.array([2, 2, 6, 6]), 2000, rngs(4, 8), PRIOR, Proposals(),
                     burn_in=1000, thin=20, anneal_steps=500)
    assert [posterior_n(res, c) for c in range(4)] == [5, 3, 5, 3]


def test_observation_errors_name_the_view():
    good = np.zeros((128, 128, 3), np.uint8)
    with pytest.raises(ObservationError, match="view 1 is missing"):
        observation_from_rgb([good, None, good], 64)
    with pytest.raises(ObservationError, match="view 2: size 100 px is not a multiple"):
        observation_from_rgb([good, good, np.zeros((100, 100, 3), np.uint8)], 64)
    with pytest.raises(ObservationError, match="view0_png: image is 64 x 64 px, expected 128"):
        observation_from_rgb([good[:64, :64]] * 3, 64, names=("view0_png", "v1", "v2"), expected_size=128)


def test_bad_scenes_get_errors_and_the_others_complete(renderer):
    from tasks.vision import infer_chunk
    bx, by = sample_tower(np.random.default_rng(1), 3, 0.2)
    pngs = {f"view{v}_png": encode_png(renderer.render(bx, by, c, 128)) for v, c in enumerate(CAMS)}
    small = encode_png(renderer.render(bx, by, CAMS[0], 96))
    scenes = [{"scene_id": "good", **pngs},
              {"scene_id": "wrong_size", **pngs, "view0_png": small},
              {"scene_id": "missing", **{k: v for k, v in pngs.items() if k != "view2_png"}},
              {"scene_id": "corrupt", **pngs, "view1_png": pngs["view1_png"][:50]},
              {"scene_id": "junk", **pngs, "view2_png": b"junk"}]
    params = VisionParams(steps=300, burn_in=100, thin=10, view_size=128)
    samples, rows = infer_chunk(scenes, params, CAMS, seed=0)
    by_id = {r["scene_id"]: r for r in rows.to_pylist()}
    assert by_id["good"]["status"] == "ok" and by_id["good"]["n_samples"] == 20
    assert "scene wrong_size: view0_png: image is 96 x 96 px" in by_id["wrong_size"]["error"]
    assert "scene missing: view2_png is missing" in by_id["missing"]["error"]
    assert "scene corrupt: view1_png is not a readable PNG" in by_id["corrupt"]["error"]
    # PIL names the buffer by its address, which would differ on a rerun: the stored row must not
    assert by_id["junk"]["error"] == ("scene junk: view2_png is not a readable PNG (UnidentifiedImageError: "
                                      "cannot identify image file in memory)"), by_id["junk"]["error"]
    assert {r["status"] for sid, r in by_id.items() if sid != "good"} == {"error"}
    assert set(samples.column("scene_id").to_pylist()) == {"good"}


def _three_block_scenes(renderer, n: int) -> list[dict]:
    """n scenes (s0, s1, ...) of random 3-block towers, as the stage reads them: the three views' PNGs."""
    rng = np.random.default_rng(9)
    scenes = []
    for i in range(n):
        bx, by = sample_tower(rng, 3, 0.2)
        scenes.append({"scene_id": f"s{i}", **{f"view{v}_png": encode_png(renderer.render(bx, by, c, 128))
                                                for v, c in enumerate(CAMS)}})
    return scenes


def test_a_chain_does_not_depend_on_the_blas_thread_count(renderer):
    """OpenBLAS splits a float32 GEMM by its thread count (1 in a Ray worker, a core each in a driver):
    unpinned, 1 and 2 threads gave other likelihoods in the 7th digit on this machine, and other samples."""
    from threadpoolctl import threadpool_limits

    from tasks.vision import infer_chunk
    scenes = _three_block_scenes(renderer, 2)
    params = VisionParams(steps=300, burn_in=100, thin=10)
    with threadpool_limits(limits=2, user_api="blas"):
        two = infer_chunk(scenes, params, CAMS, seed=3)
    with threadpool_limits(limits=1, user_api="blas"):
        one = infer_chunk(scenes, params, CAMS, seed=3)
    assert two[0].equals(one[0]) and two[1].equals(one[1])


def test_ray_chunks_match_in_process_and_feed_the_physics(renderer, ray_session):
    """Real Ray: a chunk task returns exactly what the in-process call does (per-scene seeds), and
    physics_scenes gives 20 deterministic candidate towers per scene."""
    import ray

    from tasks.vision import _infer_chunk_task, infer_chunk, physics_scenes
    scenes = _three_block_scenes(renderer, 3)
    params = VisionParams(steps=400, burn_in=100, thin=10)
    local = infer_chunk(scenes, params, CAMS, seed=3)
    s_ref, r_ref = _infer_chunk_task.remote(scenes, params, CAMS, 3)
    remote = ray.get(s_ref), ray.get(r_ref)
    assert remote[0].equals(local[0]) and remote[1].equals(local[1])
    inputs = physics_scenes(local[0])
    assert [sid for sid, _ in inputs] == ["s0", "s1", "s2"]
    for sid, towers in inputs:
        assert len(towers) == 20 and all(len(bx) == len(by) >= 2 for bx, by in towers)
    # the 20 towers a scene's runs start from do not depend on the order the samples' rows arrive in
    # (chunks finish in any order)
    again = physics_scenes(remote[0].take(np.random.default_rng(0).permutation(remote[0].num_rows)))
    assert [sid for sid, _ in again] == [sid for sid, _ in inputs]
    for (_, ours), (_, theirs) in zip(inputs, again):
        assert all(np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1]) for a, b in zip(ours, theirs))


class _Extreme:
    """A generator whose uniforms are all the largest double below 1 (normals: 0)."""

    def random(self, shape):
        return np.full(shape, np.nextafter(1.0, 0.0))

    def standard_normal(self, shape):
        return np.zeros(shape)


def test_no_move_of_probability_zero_is_picked_when_rounding_leaves_cum_under_one():
    """Move types are picked by comparing a uniform with the cumulative type probabilities; for some
    weights the last step rounds a hair under 1, and the largest uniform then passed it and picked a
    death at min_blocks (probability 0), which would take n below min_blocks."""
    prior = TowerPrior(0.3, 2, 6)
    rng = np.random.default_rng(0)
    for _ in range(3000):
        w = tuple(rng.random(3))
        if np.cumsum(Proposals(weights=w).type_probs(prior), axis=1)[2, -1] < 1.0:
            break
    else:
        pytest.fail("no weights found whose cumulative probabilities round under 1")
    res = run_chains(lambda X, n: np.zeros(len(n)), np.zeros((1, 6, 2)), np.array([2]), 5, [_Extreme()], prior,
                     Proposals(weights=w))
    assert (res.n >= 2).all() and res.proposed[0, MOVES.index("death")] == 0


def test_proposal_settings_are_checked():
    with pytest.raises(ValueError, match="birth_sd"):
        run_chains(lambda X, n: np.zeros(len(n)), np.zeros((1, 6, 2)), np.array([3]), 2, rngs(1, 0), PRIOR,
                   Proposals(birth_sd=0.0))
    with pytest.raises(ValueError, match="equally long"):
        run_chains(lambda X, n: np.zeros(len(n)), np.zeros((1, 6, 2)), np.array([3]), 2, rngs(1, 0), PRIOR,
                   Proposals(move_sd=(0.01, 0.1), above_sd=(0.01,)))
