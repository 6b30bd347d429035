"""Pooling f over episodes: exact arithmetic on hand-made scores."""

import numpy as np
import pytest

from hetero_il_ros.core.pooling import homogeneity_evidence, pool_scores


def test_episode_pool_is_the_sigmoid_of_the_mean_log_odds_per_episode():
    scores = np.array([0.9, 0.6, 0.2, 0.5, 0.99, 0.01], np.float32)
    episodes = np.array([3, 3, 3, 7, 1, 1])
    pooled = pool_scores(scores, episodes, "episode")
    z = np.log(scores / (1 - scores))
    first = 1 / (1 + np.exp(-z[:3].mean()))
    np.testing.assert_allclose(pooled, [first, first, first, 0.5, 0.5, 0.5], atol=1e-6)


def test_summed_evidence_calls_a_long_episode_and_leaves_a_short_one_uncertain():
    # 60 samples at 0.6 (log-odds 0.405 each): averaged the episode stays at 0.6, summed it is called π*'s;
    # a single sample at 0.6 is the same either way
    scores = np.array([0.6] * 60 + [0.6], np.float32)
    episodes = np.array([0] * 60 + [1])
    summed = pool_scores(scores, episodes, "episode", evidence="sum")
    np.testing.assert_allclose(pool_scores(scores, episodes, "episode"), 0.6, atol=1e-6)
    np.testing.assert_allclose(summed[:60], 1 / (1 + np.exp(-60 * np.log(1.5))), atol=1e-6)
    assert summed[0] > 0.999999 and summed[60] == pytest.approx(0.6, abs=1e-6)
    np.testing.assert_allclose(pool_scores(1 - scores, episodes, "episode", evidence="sum"), 1 - summed, atol=1e-6)


def test_rows_of_one_episode_need_not_be_contiguous():
    scores = np.array([0.8, 0.1, 0.8, 0.1], np.float32)
    pooled = pool_scores(scores, np.array([0, 1, 0, 1]), "episode")
    np.testing.assert_allclose(pooled, [0.8, 0.1, 0.8, 0.1], atol=1e-6)


def test_sample_pool_and_unknown_episodes_leave_scores_alone():
    scores = np.array([0.9, 0.1], np.float32)
    np.testing.assert_array_equal(pool_scores(scores, np.array([0, 0]), "sample"), scores)
    np.testing.assert_array_equal(pool_scores(scores, None, "episode"), scores)


def test_saturated_scores_stay_finite_and_flip_exactly():
    scores = np.array([1.0, 1.0, 0.0], np.float32)
    pooled = pool_scores(scores, np.zeros(3, int), "episode")
    assert np.isfinite(pooled).all() and pooled[0] > 0.5
    np.testing.assert_allclose(pool_scores(1 - scores, np.zeros(3, int), "episode"), 1 - pooled, atol=1e-6)


def test_unknown_pool_is_refused():
    with pytest.raises(ValueError, match="pool must be one of"):
        pool_scores(np.zeros(2), None, "trajectory")
    with pytest.raises(ValueError, match="evidence must be one of"):
        pool_scores(np.zeros(2), None, "episode", evidence="median")


def test_homogeneity_evidence_prefers_the_description_that_made_the_scores():
    """Scores drawn as a calibrated f would give them: whole-episode skill vs skill drawn per sample."""
    rng = np.random.default_rng(0)
    episodes = np.arange(2000) // 40
    whole = rng.random(50)[episodes] < 0.5
    apart = rng.random(2000) < 0.5

    def scores(optimal):  # log-odds ~ N(+-1, 1): weak evidence per sample
        return 1 / (1 + np.exp(-(np.where(optimal, 1.0, -1.0) + rng.normal(size=len(optimal)))))

    assert homogeneity_evidence([scores(whole)], [episodes]) > 0.1
    assert homogeneity_evidence([scores(apart)], [episodes]) < -0.05


def _brute_force_posterior(log_l, pi, rho):
    """P(good at t | evidence) by summing over every good/bad sequence of one chain."""
    import itertools

    n = len(log_l)
    post, total = np.zeros(n), 0.0
    for seq in itertools.product([0, 1], repeat=n):
        p = pi if seq[0] else 1 - pi
        for a, b in itertools.pairwise(seq):
            p *= rho * (a == b) + (1 - rho) * (pi if b else 1 - pi)
        p *= np.exp(sum(ll for ll, g in zip(log_l, seq, strict=True) if g))
        total += p
        post += p * np.array(seq)
    return post / total, np.log(total)


def test_markov_pool_is_exact_forward_backward_over_chains_of_any_length():
    from hetero_il_ros.core.pooling import _Chains

    rng = np.random.default_rng(0)
    episodes = np.array([3, 3, 3, 3, 1, 1, 7, 3, 1])  # rows of an episode need not be contiguous
    log_l = rng.normal(scale=2.0, size=len(episodes))
    chains = _Chains(episodes)
    for pi, rho in ((0.3, 0.0), (0.3, 0.8), (0.7, 0.99)):
        post = chains.smooth(log_l, pi, rho)
        total = chains.forward(log_l, pi, rho)[1]
        want_total = 0.0
        for e in np.unique(episodes):
            rows = np.flatnonzero(episodes == e)
            want, log_z = _brute_force_posterior(log_l[rows], pi, rho)
            np.testing.assert_allclose(post[rows], want, rtol=1e-9)
            want_total += log_z
        assert total == pytest.approx(want_total, rel=1e-9)


def test_markov_pool_finds_lapses_inside_episodes_and_whole_episodes_alike():
    from hetero_il_ros.core.fleet_sim import lapse_schedule
    from hetero_il_ros.core.pooling import markov_pool

    rng = np.random.default_rng(1)
    good = lapse_schedule(4000, 0.4, 20.0, rng)
    episodes = np.arange(4000) // 1000
    noisy = 1 / (1 + np.exp(-(np.where(good, 1.0, -1.0) + rng.normal(scale=1.5, size=4000))))
    (pooled,), rho = markov_pool([noisy], [episodes])
    assert 0.9 <= rho < 0.999  # runs of tens of steps: neither sample-wise nor whole episodes
    assert ((pooled > 0.5) == good).mean() > ((noisy > 0.5) == good).mean() + 0.1
    whole = np.repeat(rng.random(20) < 0.5, 200)
    noisy = 1 / (1 + np.exp(-(np.where(whole, 1.0, -1.0) + rng.normal(scale=1.5, size=4000))))
    (pooled,), rho = markov_pool([noisy], [np.arange(4000) // 200])
    assert rho >= 0.995 and ((pooled > 0.5) == whole).mean() > 0.99
