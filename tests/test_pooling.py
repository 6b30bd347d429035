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
