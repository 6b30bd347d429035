"""Synthetic fleets with known optimal and suboptimal (s, a) densities, for tests and benchmarks.

States s ~ N(0, I). The optimal policy acts a = A s + noise, the suboptimal one a = B s + c + noise,
both with isotropic Gaussian noise, so P(z = 1 | s, a) is known in closed form. Each demonstrator
has exactly round(alpha_i · n) optimal samples, shuffled, so its realised expertise is alpha_i.
With `episode_length`, samples come in episodes of that length, each wholly optimal or not
(round(alpha_i · episodes) of them optimal), and the fleet records which episode each sample is in.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from hetero_il_ros.core.dataset import FleetDataset, GroundTruth


@dataclass(frozen=True)
class SyntheticPolicies:
    gain_opt: np.ndarray  # A (action_dim, state_dim)
    gain_sub: np.ndarray  # B
    offset_sub: np.ndarray  # c
    noise: float

    def posterior(self, states: np.ndarray, actions: np.ndarray, prior: float = 0.5) -> np.ndarray:
        """P(optimal | s, a) under an optimal-sample prior `prior` (0.5 matches f with a' = 0.5)."""
        d_opt = ((actions - states @ self.gain_opt.T) ** 2).sum(axis=1)
        d_sub = ((actions - states @ self.gain_sub.T - self.offset_sub) ** 2).sum(axis=1)
        log_ratio = (d_sub - d_opt) / (2 * self.noise**2) + np.log(prior / (1 - prior))
        return 1.0 / (1.0 + np.exp(-log_ratio))


def synthetic_fleet(
    alphas: Sequence[float],
    samples: int = 2000,
    state_dim: int = 4,
    action_dim: int = 2,
    separation: float = 2.0,
    noise: float = 0.5,
    seed: int = 0,
    episode_length: int | None = None,
) -> tuple[FleetDataset, GroundTruth, SyntheticPolicies]:
    """A fleet of len(alphas) demonstrators; `separation` scales how far apart the two policies act."""
    rng = np.random.default_rng(seed)
    gain_opt = rng.normal(size=(action_dim, state_dim)) / np.sqrt(state_dim)
    direction = rng.normal(size=(action_dim, state_dim))
    gain_sub = gain_opt + separation * 0.5 * direction / np.linalg.norm(direction)
    offset = rng.normal(size=action_dim)
    offset_sub = separation * 0.5 * offset / np.linalg.norm(offset)
    policies = SyntheticPolicies(gain_opt, gain_sub, offset_sub, noise)
    arrays, labels, episodes = {}, {}, {}
    for i, alpha in enumerate(alphas):
        demo_id = f"demo_{i}"
        if episode_length is None:
            optimal = np.zeros(samples, bool)
            optimal[: round(alpha * samples)] = True
            rng.shuffle(optimal)
        else:
            episodes[demo_id] = np.arange(samples) // episode_length
            n_episodes = int(episodes[demo_id][-1]) + 1
            optimal_episode = np.zeros(n_episodes, bool)
            optimal_episode[: round(alpha * n_episodes)] = True
            rng.shuffle(optimal_episode)
            optimal = optimal_episode[episodes[demo_id]]
        states = rng.normal(size=(samples, state_dim))
        mean_action = np.where(optimal[:, None], states @ gain_opt.T, states @ gain_sub.T + offset_sub)
        actions = mean_action + noise * rng.normal(size=(samples, action_dim))
        arrays[demo_id] = (states.astype(np.float32), actions.astype(np.float32))
        labels[demo_id] = optimal
    truth = GroundTruth(labels, {d: float(lab.mean()) for d, lab in labels.items()})
    return FleetDataset.from_arrays(arrays, episodes=episodes or None), truth, policies
