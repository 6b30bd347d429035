"""Pooling f's evidence over an episode: one operator, one skill level, for a whole episode.

f labels each (s, a) on its own, but single pairs are often ambiguous: from the shared reset
states π* and an early checkpoint act almost alike, so the paper's per-sample labels mislabel the
first steps of good episodes (BENCHMARKS.md, "Where the general test's errors are"). When whole
episodes come from one policy, every sample of an episode carries evidence about all the others.
Pooling adds the per-sample log-odds, averaged: the episode's score is sigmoid(mean logit f).
It is wrong for operators whose skill switches inside an episode; `homogeneity_evidence` says
from f itself which of the two descriptions of the fleet explains the recordings better.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from hetero_il_ros.core.dataset import FleetDataset

POOLS = ("sample", "episode")
_EPS = 1e-6  # scores are clipped to [eps, 1 - eps] before taking log-odds
_CHUNK = 20_000  # samples per (samples x grid) block: bounds memory on large fleets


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


def pool_fleet(scores: list[np.ndarray], dataset: FleetDataset, pool: str) -> list[np.ndarray]:
    """`pool_scores` for every demonstrator of the fleet, each over its own episodes."""
    return [pool_scores(s, d.episodes, pool) for s, d in zip(scores, dataset, strict=True)]


def homogeneity_evidence(
    scores: list[np.ndarray], episodes: list[np.ndarray], alpha_prime: float = 0.5, grid: int = 199
) -> float:
    """Nats per sample by which "each episode is wholly optimal or not" beats "each sample is, independently".

    f (calibrated to the prior a') gives every sample's likelihood ratio optimal : suboptimal,
    l_t = odds(f_t) / odds(a'). For demonstrator i with expertise a:
      episodes whole:   log L = sum_e log(a prod_t l_t + 1 - a)
      samples apart:    log L = sum_t log(a l_t + 1 - a)
    each maximised over a on a grid. Positive: pooling over episodes fits the recordings; negative:
    operators change skill inside episodes and pool="sample" is the right model.
    """
    a = np.linspace(0.5 / grid, 1 - 0.5 / grid, grid)
    log_a, log_1a = np.log(a), np.log1p(-a)
    total, n = 0.0, 0
    for s, ep in zip(scores, episodes, strict=True):
        log_l = logit(s) - np.log(alpha_prime / (1 - alpha_prime))
        _, group = np.unique(ep, return_inverse=True)
        log_l_episode = np.bincount(group, weights=log_l)
        whole = np.logaddexp(log_a + log_l_episode[:, None], log_1a).sum(axis=0).max()
        apart = sum(
            np.logaddexp(log_a + log_l[k : k + _CHUNK, None], log_1a).sum(axis=0) for k in range(0, len(log_l), _CHUNK)
        )
        total += whole - apart.max()
        n += len(s)
    return float(total / n)
