"""Pooling f's evidence over an episode: one operator, one skill level, for a whole episode.

f labels each (s, a) on its own, but single pairs are often ambiguous: from the shared reset
states π* and an early checkpoint act almost alike, so the paper's per-sample labels mislabel the
first steps of good episodes (BENCHMARKS.md, "Where the general test's errors are"). When whole
episodes come from one policy, every sample of an episode carries evidence about all the others.
Pooling adds the per-sample log-odds, averaged: the episode's score is sigmoid(mean logit f).
It is wrong for operators whose skill switches inside an episode; `episode_agreement` measures
how far the per-sample labels agree with their episode's, so such fleets can be spotted.
"""

from __future__ import annotations

import numpy as np

POOLS = ("sample", "episode")
_EPS = 1e-6  # scores are clipped to [eps, 1 - eps] before taking log-odds


def logit(scores: np.ndarray) -> np.ndarray:
    x = np.clip(np.asarray(scores, np.float64), _EPS, 1 - _EPS)
    return np.log(x) - np.log1p(-x)


def pool_scores(scores: np.ndarray, episodes: np.ndarray | None, pool: str) -> np.ndarray:
    """Each sample's score pooled as `pool` says; unchanged for 'sample' or when episodes are unknown."""
    if pool not in POOLS:
        raise ValueError(f"pool must be one of {POOLS}, got {pool!r}")
    if pool == "sample" or episodes is None:
        return np.asarray(scores, np.float32)
    _, group = np.unique(episodes, return_inverse=True)
    z = logit(scores)
    mean = np.bincount(group, weights=z) / np.bincount(group)
    return (1.0 / (1.0 + np.exp(-mean[group]))).astype(np.float32)


def episode_agreement(scores: list[np.ndarray], pooled: list[np.ndarray]) -> float:
    """Fraction of samples whose own label (f > 0.5) equals their episode's pooled label."""
    own = np.concatenate(scores) > 0.5
    return float(np.mean(own == (np.concatenate(pooled) > 0.5)))
