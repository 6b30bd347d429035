"""Pooling f's evidence over an episode: one operator, one skill level, for a whole episode.

f labels each (s, a) on its own, but single pairs are often ambiguous: from the shared reset
states π* and an early checkpoint act almost alike, so the paper's per-sample labels mislabel the
first steps of good episodes (that is where the general test's α errors come from). When whole
episodes come from one policy, every sample of an episode carries evidence about all the others.
Pooling combines the per-sample log-odds (EVIDENCE): averaged, the episode's score is
sigmoid(mean logit f) and an episode weighs as one sample; summed, sigmoid(Σ logit f), every
sample's evidence counts, as for independent draws, and a long episode is called one way or the
other. The paper's hard E-step reads only the sign, the same either way; a model whose α is the
mean of these scores reads their size (core/stage1_consensus.py). Either is wrong for operators
whose skill switches inside an episode; `homogeneity_evidence` says from f itself which of the two
descriptions of the fleet explains the recordings better.

`pool="markov"` covers both and what lies between: within each episode, skill is a two-state
Markov chain (good / not) whose stationary law is the operator's expertise and whose persistence
(how likely a step keeps its predecessor's skill) is chosen from PERSISTENCE by the likelihood of
the whole fleet's evidence; each sample's score is its smoothed posterior (forward-backward). Skill
that lapses for tens of steps inside an episode is pooled over those steps only.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from hetero_il_ros.core.dataset import FleetDataset

POOLS = ("sample", "episode", "markov")
EVIDENCE = ("mean", "sum")  # how an episode's samples' log-odds combine (module docstring)
# markov: persistences tried (probability that a step keeps its predecessor's skill rather than
# drawing it afresh): 0 is pool="sample", values near 1 approach pool="episode".
PERSISTENCE = (0.0, 0.5, 0.8, 0.9, 0.95, 0.97, 0.98, 0.99, 0.995, 0.999)
_LOG_L_CLIP = 30.0
_EPS = 1e-6  # scores are clipped to [eps, 1 - eps] before taking log-odds
_CHUNK = 20_000  # samples per (samples x grid) block: bounds memory on large fleets


def logit(scores: np.ndarray) -> np.ndarray:
    x = np.clip(np.asarray(scores, np.float64), _EPS, 1 - _EPS)
    return np.log(x) - np.log1p(-x)


def pool_scores(scores: np.ndarray, episodes: np.ndarray | None, pool: str, evidence: str = "mean") -> np.ndarray:
    """Each sample's score pooled as `pool` says, its episode's log-odds combined as `evidence` says;
    unchanged for 'sample' or when episodes are unknown."""
    if pool not in POOLS:
        raise ValueError(f"pool must be one of {POOLS}, got {pool!r}")
    if evidence not in EVIDENCE:
        raise ValueError(f"evidence must be one of {EVIDENCE}, got {evidence!r}")
    if pool == "sample" or episodes is None:
        return np.asarray(scores, np.float32)
    _, group = np.unique(episodes, return_inverse=True)
    combined = np.bincount(group, weights=logit(scores))
    if evidence == "mean":
        combined /= np.bincount(group)
    return (1.0 / (1.0 + np.exp(-np.clip(combined[group], -_LOG_L_CLIP, _LOG_L_CLIP)))).astype(np.float32)


def pool_fleet(
    scores: list[np.ndarray],
    dataset: FleetDataset,
    pool: str,
    calibration: float | Sequence[float] = 0.5,
    evidence: str = "mean",
) -> list[np.ndarray]:
    """`pool_scores` for every demonstrator of the fleet, each over its own episodes.

    `calibration` (markov only): the prior the scores are calibrated to, one for the fleet or one
    per demonstrator; a score's evidence is its odds over that prior's.
    """
    if pool == "markov" and dataset.has_episodes:
        return markov_pool(scores, [d.episodes for d in dataset], calibration)[0]
    return [
        pool_scores(s, d.episodes, "sample" if pool == "markov" else pool, evidence)
        for s, d in zip(scores, dataset, strict=True)
    ]


def markov_pool(
    scores: list[np.ndarray], episodes: list[np.ndarray], calibration: float | Sequence[float] = 0.5
) -> tuple[list[np.ndarray], float]:
    """Smoothed posteriors under the persistence (of PERSISTENCE) that explains the fleet best, and that persistence."""
    priors = np.broadcast_to(np.clip(np.asarray(calibration, np.float64), _EPS, 1 - _EPS), (len(scores),))
    chains = []
    for s, ep, prior in zip(scores, episodes, priors, strict=True):
        log_l = np.clip(logit(s) - np.log(prior / (1 - prior)), -_LOG_L_CLIP, _LOG_L_CLIP)
        chains.append((_Chains(ep), log_l, float(np.clip(np.mean(s), 0.01, 0.99))))
    best = max(PERSISTENCE, key=lambda rho: sum(c.forward(log_l, pi, rho)[1] for c, log_l, pi in chains))
    return [c.smooth(log_l, pi, best).astype(np.float32) for c, log_l, pi in chains], best


class _Chains:
    """One demonstrator's episodes as chains, stepped through all at once (longest first, no padding)."""

    def __init__(self, episodes: np.ndarray):
        _, group = np.unique(episodes, return_inverse=True)
        rows = np.argsort(group, kind="stable")  # each episode's rows, in recording order
        lengths = np.bincount(group)
        by_length = np.argsort(-lengths, kind="stable")
        starts = np.concatenate([[0], np.cumsum(lengths)])[:-1]
        self.rows, self.lengths = rows, lengths[by_length]
        self.starts = starts[by_length]
        self.active = [int(np.searchsorted(-self.lengths, -t, side="right")) for t in range(1, self.lengths[0] + 1)]

    def _at(self, t: int) -> np.ndarray:
        return self.rows[self.starts[: self.active[t]] + t]

    def forward(self, log_l: np.ndarray, pi: float, rho: float) -> tuple[list[np.ndarray], float]:
        """Filtered P(good) at every step of every chain, and the log-likelihood of the evidence."""
        out, total = [], 0.0
        prev = None
        for t in range(len(self.active)):
            lik = np.exp(log_l[self._at(t)])
            pred = np.full(len(lik), pi) if prev is None else rho * prev[: len(lik)] + (1 - rho) * pi
            num = pred * lik
            den = num + (1 - pred)
            total += float(np.log(den).sum())
            prev = num / den
            out.append(prev)
        return out, total

    def smooth(self, log_l: np.ndarray, pi: float, rho: float) -> np.ndarray:
        """P(good | the whole episode) for every sample (forward-backward)."""
        filtered, _ = self.forward(log_l, pi, rho)
        post = np.empty(len(log_l))
        back = np.ones(len(filtered[-1])), np.ones(len(filtered[-1]))  # backward messages (good, bad), scaled
        for t in range(len(self.active) - 1, -1, -1):
            f = filtered[t]
            b_good, b_bad = back[0][: len(f)], back[1][: len(f)]
            g = f * b_good
            post[self._at(t)] = g / (g + (1 - f) * b_bad)
            if t:
                lik = np.exp(log_l[self._at(t)])
                e_good, e_bad = lik * b_good, b_bad  # emission times backward message at step t
                n_prev = self.active[t - 1]
                stay_good = rho + (1 - rho) * pi
                stay_bad = rho + (1 - rho) * (1 - pi)
                new_good = stay_good * e_good + (1 - stay_good) * e_bad
                new_bad = (1 - stay_bad) * e_good + stay_bad * e_bad
                scale = new_good + new_bad
                nb_good, nb_bad = np.ones(n_prev), np.ones(n_prev)
                nb_good[: len(f)], nb_bad[: len(f)] = new_good / scale, new_bad / scale
                back = nb_good, nb_bad
        return post


def homogeneity_evidence(
    scores: list[np.ndarray], episodes: list[np.ndarray], alpha_prime: float | Sequence[float] = 0.5, grid: int = 199
) -> float:
    """Nats per sample by which "each episode is wholly optimal or not" beats "each sample is, independently".

    f (calibrated to the prior a') gives every sample's likelihood ratio optimal : suboptimal,
    l_t = odds(f_t) / odds(a'). For demonstrator i with expertise a:
      episodes whole:   log L = sum_e log(a prod_t l_t + 1 - a)
      samples apart:    log L = sum_t log(a l_t + 1 - a)
    each maximised over a on a grid. `alpha_prime` is the prior f is calibrated to: one for the
    paper's f, or one per demonstrator for posteriors that already know who recorded the sample.
    Positive: pooling over episodes fits the recordings; negative:
    operators change skill inside episodes and pool="sample" is the right model.
    """
    a = np.linspace(0.5 / grid, 1 - 0.5 / grid, grid)
    log_a, log_1a = np.log(a), np.log1p(-a)
    total, n = 0.0, 0
    priors = np.broadcast_to(np.clip(np.asarray(alpha_prime, np.float64), _EPS, 1 - _EPS), (len(scores),))
    for s, ep, prior in zip(scores, episodes, priors, strict=True):
        log_l = logit(s) - np.log(prior / (1 - prior))
        _, group = np.unique(ep, return_inverse=True)
        log_l_episode = np.bincount(group, weights=log_l)
        whole = np.logaddexp(log_a + log_l_episode[:, None], log_1a).sum(axis=0).max()
        apart = sum(
            np.logaddexp(log_a + log_l[k : k + _CHUNK, None], log_1a).sum(axis=0) for k in range(0, len(log_l), _CHUNK)
        )
        total += whole - apart.max()
        n += len(s)
    return float(total / n)
