"""What Stage 2 asks of the SB3 SAC actor beyond RL: behaviour cloning and the density π(a|s).

BC trains the same actor network SAC would (one policy architecture for every method): the
deterministic action tanh(mean), which is what evaluation plays, is regressed (MSE) onto the
demonstrated action scaled to SAC's [-1, 1]. MSE rather than maximum likelihood: likelihood of a
tanh-squashed Gaussian needs atanh of actions at the bounds and drives log σ to its clamp.

The actor and the critics see states standardised by fixed statistics of the demonstrations
(`StandardisedStates`). Hopper's velocities are ~10x its joint angles; unscaled, a clone of 3000
π* samples overfits and its return falls as its loss falls (measured on Hopper). The
snapshot `policy_from_sb3` folds the standardisation into the first layer (`fold_into`), so a trained actor is
still the plain MLP that core.demonstrators plays.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor


def scaled_actions(model, actions: np.ndarray) -> np.ndarray:
    """Env-unit actions in SAC's [-1, 1] coordinates (clipped: a recorded action may sit on a bound)."""
    return np.clip(model.policy.scale_action(np.asarray(actions, np.float32)), -1.0, 1.0).astype(np.float32)


class StandardisedStates(BaseFeaturesExtractor):
    """(s - mean) / std with fixed statistics: an SB3 features extractor, saved in the policy's state_dict."""

    def __init__(self, observation_space, mean: list[float], std: list[float]):
        super().__init__(observation_space, len(mean))
        self.register_buffer("mean", torch.tensor(mean, dtype=torch.float32))
        self.register_buffer("std", torch.tensor(std, dtype=torch.float32))

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        return (observations - self.mean) / self.std

    def fold_into(self, weight: np.ndarray, bias: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The next linear layer on raw states: W (s - m) / d + b = (W / d) s + (b - (W / d) m)."""
        w = weight / self.std.numpy().astype(np.float64)
        return w, bias - w @ self.mean.numpy().astype(np.float64)


def standardisation_kwargs(states: np.ndarray) -> dict:
    """SB3 policy_kwargs that standardise states by these samples' mean and std (floored: constant dims)."""
    std = np.maximum(states.std(axis=0), 1e-3)
    return {
        "features_extractor_class": StandardisedStates,
        "features_extractor_kwargs": {"mean": states.mean(axis=0).tolist(), "std": std.tolist()},
    }


def behaviour_cloning(
    model, states: np.ndarray, actions: np.ndarray, steps: int, batch: int, rng: np.random.Generator
) -> float:
    """`steps` Adam updates of the actor (its own SB3 optimiser) on MSE; returns the mean loss."""
    actor = model.actor
    obs = torch.as_tensor(states, dtype=torch.float32)
    target = torch.as_tensor(scaled_actions(model, actions))
    total = 0.0
    actor.set_training_mode(True)
    for _ in range(steps):
        idx = torch.from_numpy(rng.integers(0, len(obs), size=batch))
        loss = F.mse_loss(actor(obs[idx], deterministic=True), target[idx])
        actor.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        actor.optimizer.step()
        total += loss.item()
    actor.set_training_mode(False)
    return total / steps


@torch.no_grad()
def actor_log_prob(model, states: np.ndarray, actions: np.ndarray, batch: int = 65_536) -> np.ndarray:
    """log π(a|s) of env-unit actions under the current squashed-Gaussian actor (in [-1, 1] coordinates)."""
    actor = model.actor
    scaled = scaled_actions(model, actions)
    out = np.empty(len(states), np.float64)
    for start in range(0, len(states), batch):
        obs = torch.as_tensor(states[start : start + batch], dtype=torch.float32)
        mean, log_std, _ = actor.get_action_dist_params(obs)
        dist = actor.action_dist.proba_distribution(mean, log_std)
        out[start : start + len(obs)] = dist.log_prob(torch.as_tensor(scaled[start : start + batch])).numpy()
    return out
