"""The learned reward log f(s, a): computed in batches, put in place of the env's reward, kept fresh.

Reward = log(max(f, floor)) - log(floor) by default, in [0, -log floor]. f is a sigmoid, so it
underflows to exactly 0 in float32 once the logit is below about -88, and log 0 = -inf would poison
SAC's critic; the floor (1e-6 by default) bounds the penalty of an action f is sure is not optimal.
The shift by -log(floor) keeps every preference between actions that log f expresses, but in tasks
that end an episode when the robot falls (Hopper, Walker2d, Ant) a reward that is never positive
pays the agent to fall at once: measured, the scoring method on the unshifted log f was down to
a true return of 2-4 (a fall in the first steps) by its second iteration on both Hopper fleets.
`shift=False` gives the paper's reward literally, for tasks without termination or to reproduce
that failure.

Stale rewards: SB3 stores each transition's reward when it is collected, and f changes every
iteration. We relabel the whole replay buffer after every update of f (one batched forward pass,
~3 µs per transition on one core) rather than at sample time (one 256-row forward per gradient
step, ~0.4 ms): at 5k gradient steps per iteration the full relabel is cheaper until the buffer
holds ~600k transitions, more than this project's runs collect, and it needs no custom buffer
class. `bench/stage2.py --relabel-cost` measures both.
"""

from __future__ import annotations

from collections.abc import Callable

import gymnasium as gym
import numpy as np

from hetero_il_ros.core.scoring_model import ScoringModel

RewardFn = Callable[[np.ndarray, np.ndarray], np.ndarray]  # (states (B, ds), actions (B, da)) -> rewards (B,)


def log_score(
    model: ScoringModel, states: np.ndarray, actions: np.ndarray, floor: float = 1e-6, shift: bool = True
) -> np.ndarray:
    """log(max(f(s, a), floor)), minus log(floor) if `shift`, for raw states and actions (env units), as float32."""
    x = np.concatenate([np.asarray(states, np.float32), np.asarray(actions, np.float32)], axis=1)
    reward = np.log(np.maximum(model.score(x), np.float32(floor)))
    return reward - np.float32(np.log(floor)) if shift else reward


class LogScoreReward(gym.Wrapper):
    """Replaces the env's reward by `reward_fn(s, a)`; the true reward goes to info["true_reward"] only.

    The learner trains on what `step` returns, so it never sees the true reward; evaluation code
    may read it from `info`.
    """

    def __init__(self, env: gym.Env, reward_fn: RewardFn):
        super().__init__(env)
        self.reward_fn = reward_fn
        self._obs: np.ndarray | None = None

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self._obs = obs
        return obs, info

    def step(self, action):
        if self._obs is None:
            raise RuntimeError("step() before reset(): the reward needs the state the action was taken in")
        reward = float(self.reward_fn(self._obs[None], np.asarray(action)[None])[0])
        obs, true_reward, terminated, truncated, info = self.env.step(action)
        self._obs = obs
        return obs, reward, terminated, truncated, {**info, "true_reward": float(true_reward)}


def buffer_transitions(model, last: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """States and env-unit actions in the SB3 model's replay buffer, oldest first; only the `last` n if given."""
    buf = model.replay_buffer
    order = (np.arange(_stored(buf)) + (buf.pos if buf.full else 0)) % buf.buffer_size
    return _rows(model, order if last is None else order[len(order) - min(last, len(order)) :])


def relabel_replay_buffer(model, reward_fn: RewardFn) -> int:
    """Recompute every stored reward with the current f, in place; returns how many were relabelled."""
    buf = model.replay_buffer
    size = _stored(buf)
    if size:
        buf.rewards[:size] = reward_fn(*_rows(model, np.arange(size))).reshape(size, buf.n_envs)
    return size * buf.n_envs


def _stored(buf) -> int:
    return buf.buffer_size if buf.full else buf.pos


def _rows(model, index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The buffer stores actions scaled to [-1, 1]; f was trained on env units, so they are unscaled."""
    buf = model.replay_buffer
    states = buf.observations[index].reshape(-1, buf.obs_shape[0])
    return states, model.policy.unscale_action(buf.actions[index].reshape(-1, buf.action_dim))
