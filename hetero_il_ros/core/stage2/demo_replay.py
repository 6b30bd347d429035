"""The demonstrations in SAC's replay: a fixed share of every minibatch is the fleet's own transitions.

SAC on log f alone learns only from its own early, poor experience, and at this machine's ~100 env
steps/s a run cannot wait for it. RLPD (Ball et al. 2023) samples offline transitions beside the
agent's in every minibatch — half and half — with layer-normalised critics (critics.py), and
reaches expert returns in a small fraction of plain SAC's steps. Here the offline data are the
demonstrations Stage 1 trusts: bags are sequential, so within an episode the row of step t + 1 is
the successor of step t, and (s, a, s') is known. An episode's last recorded row has no successor,
and whether the episode ended there by termination is not recorded, so by default it is left out
and no demonstration transition is terminal. With `terminated_rows` (Stage2Config.demo_terminals)
an episode that ended before the task's time limit, and after which the demonstrator recorded
another, is read as terminated there: its last row is a terminal transition, so the critic learns
from the demonstrations too that a fall ends the reward.

Which rows: D_opt, the positive set Stage 2 keeps (`set_rows` when it is relabelled), so the
critic learns the value of what f calls optimal. Rewards: the same log f as the agent's, recomputed
whenever f changes (`set_rewards`) — nothing reads the recorded reward.
"""

from __future__ import annotations

import numpy as np
import torch
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.type_aliases import ReplayBufferSamples

from hetero_il_ros.core.dataset import FleetDataset
from hetero_il_ros.core.errors import FleetError


def _episode_steps(dataset: FleetDataset, what: str, setting: str) -> list[tuple[np.ndarray, np.ndarray]]:
    """Each demonstration's episode and step numbers, in `features()` order, which `what` needs;
    without them the error names the `setting` that trains without it.

    Bags and the fleet transport carry them; a fleet built from arrays alone has none.
    """
    if not all(d.episodes is not None and d.steps is not None for d in dataset):
        raise FleetError(
            f"{what} needs each sample's episode and step numbers, and this fleet has none: "
            f"record the fleet as bags (or through the fleet transport), or train with {setting}"
        )
    return [(np.asarray(d.episodes, np.int64), np.asarray(d.steps, np.int64)) for d in dataset]


def successor_rows(dataset: FleetDataset) -> np.ndarray:
    """For every row in `features()` order, the row of its next step in the same episode, or -1.

    A row whose next step was not recorded, or was dropped as non-finite, has no successor.
    """
    out = []
    numbers = _episode_steps(dataset, "demonstration replay", "demo_ratio = 0")
    for (episodes, steps), start in zip(numbers, dataset.offsets()[:-1], strict=True):
        follows = (episodes[1:] == episodes[:-1]) & (steps[1:] == steps[:-1] + 1)
        nxt = np.full(len(episodes), -1, np.int64)
        nxt[:-1][follows] = start + np.flatnonzero(follows) + 1
        out.append(nxt)
    return np.concatenate(out)


def terminated_rows(dataset: FleetDataset, time_limit: int | None) -> np.ndarray:
    """For every row in `features()` order, whether its episode terminated right after it.

    That is read from the recording alone: the row is its episode's last, the episode is shorter
    than `time_limit` steps (None: no limit, every episode that ended early counts), and the
    demonstrator's next row starts a new episode at step 0 — so the end of a recording (the sample
    budget may cut its last episode) does not read as a termination. An episode whose last rows
    were dropped as non-finite reads as ending at its last kept row; so does one the operator
    stopped early by hand, which is why this is an option.
    """
    out = []
    for episodes, steps in _episode_steps(dataset, "reading demonstration terminals", "demo_terminals off"):
        ended = np.zeros(len(episodes), bool)
        ended[:-1] = (episodes[1:] != episodes[:-1]) & (steps[1:] == 0)
        if time_limit is not None:
            ended &= steps + 1 < time_limit
        out.append(ended)
    return np.concatenate(out)


class DemoReplayBuffer(ReplayBuffer):
    """SB3's replay buffer whose `sample` draws `demo_ratio` of each batch from demonstration transitions.

    The agent's part is SB3's own buffer, unchanged (saved and loaded as always); the demonstration
    part is rebuilt from the fleet by the trainer (`set_demonstrations`), so a checkpoint need not
    hold it. Until demonstrations are set, or when the chosen rows have no transitions, every
    sample is the agent's.
    """

    def __init__(self, *args, demo_ratio: float = 0.5, **kwargs):
        super().__init__(*args, **kwargs)
        if not 0.0 <= demo_ratio < 1.0:
            raise ValueError(f"demo_ratio must lie in [0, 1), got {demo_ratio}")
        self.demo_ratio = demo_ratio
        self._obs = self._next_obs = self._actions = np.empty((0, 0), np.float32)
        self._rewards = np.empty(0, np.float32)
        self._dones = np.empty((0, 1), np.float32)
        self._rows = self._active = np.empty(0, np.int64)

    def set_demonstrations(
        self, states: np.ndarray, actions: np.ndarray, successor: np.ndarray, terminated: np.ndarray | None = None
    ) -> None:
        """Every demonstration row: raw states, actions in SAC's [-1, 1] units, each row's successor
        (-1: none) and, optionally, whether its episode terminated after it (`terminated_rows`)."""
        ends = np.zeros(len(successor), bool) if terminated is None else np.asarray(terminated, bool) & (successor < 0)
        self._rows = np.flatnonzero((successor >= 0) | ends)  # demonstration rows that are transitions
        self._obs = np.asarray(states[self._rows], np.float32)
        # a terminal transition's next state is never read (its target is the reward alone): its own state
        self._next_obs = np.asarray(states[np.where(ends[self._rows], self._rows, successor[self._rows])], np.float32)
        self._dones = ends[self._rows].astype(np.float32).reshape(-1, 1)
        self._actions = np.asarray(actions[self._rows], np.float32)
        self._rewards = np.zeros(len(self._rows), np.float32)
        self._active = np.arange(len(self._rows))

    @property
    def rows(self) -> np.ndarray:
        """The dataset row each demonstration transition starts at (what its reward is computed from)."""
        return self._rows

    def set_rows(self, rows: np.ndarray) -> int:
        """Sample only the transitions that start at these dataset rows (D_opt); returns how many there are."""
        self._active = np.flatnonzero(np.isin(self._rows, rows))
        return len(self._active)

    def set_rewards(self, rewards: np.ndarray) -> None:
        self._rewards = np.asarray(rewards, np.float32).reshape(-1)

    def demo_count(self, batch_size: int) -> int:
        """How many rows of a `batch_size` sample are demonstration transitions: the last ones."""
        return round(self.demo_ratio * batch_size) if len(self._active) else 0

    def sample(self, batch_size: int, env=None) -> ReplayBufferSamples:
        n_demo = self.demo_count(batch_size)
        agent = super().sample(batch_size - n_demo, env)
        if n_demo == 0:
            return agent
        pick = self._active[np.random.randint(0, len(self._active), size=n_demo)]
        demo = ReplayBufferSamples(
            self.to_torch(self._normalize_obs(self._obs[pick], env)),
            self.to_torch(self._actions[pick]),
            self.to_torch(self._normalize_obs(self._next_obs[pick], env)),
            self.to_torch(self._dones[pick]).to(agent.dones.dtype),
            self.to_torch(self._normalize_reward(self._rewards[pick].reshape(-1, 1), env)),
        )
        return ReplayBufferSamples(
            *(None if a is None else torch.cat([a, d]) for a, d in zip(agent, demo, strict=True))
        )
