"""Stage 2's SAC: SB3's update with behaviour cloning inside the actor loss, written with fewer kernels.

Why not SB3's `SAC.train` with the clone added from outside: the clone then needs an actor pass
and a critic pass of its own over a batch of positives, and its own backward pass — measured on
Hopper, 4.8 ms of a 21 ms update, which made the trainer 1.23x plain SAC in its SAC phase. Inside
the update the clone is almost free when demonstration replay is on: the demonstration part of
SAC's own minibatch is a sample of D_opt, so its deterministic actions tanh(mean) come out of the
actor pass SAC makes anyway, the mean |Q| that scales the clone out of the actor loss's critic
pass, and one backward pass serves both terms. Without demonstration replay the positives are
drawn apart and ride along in the same actor pass.

The objective is TD3+BC's (Fujimoto & Gu 2021) on SAC's actor loss:

    actor loss = mean(ent_coef · log π(ã|s) - min Q(s, ã))  +  w · mean|min Q(s, ã)| · MSE(tanh(μ(s_+)), a_+)

(min Q: the mean Q where SACConfig.n_critics makes an ensemble of more than two, REDQ's objective)

with ã ~ π(·|s) over SAC's minibatch, (s_+, a_+) the cloning rows, the mean |Q| detached (it only
puts the two terms on one scale). The rest is SB3's update in SB3's order — entropy coefficient,
critic, actor, target — with fused Adam (one kernel per network), the target update as one foreach
lerp, and the losses read back once per `train` call instead of once per step.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F
from stable_baselines3 import SAC
from stable_baselines3.common.type_aliases import ReplayBufferSamples

from hetero_il_ros.core.stage2.demo_replay import DemoReplayBuffer

LOGGED = ("actor_loss", "critic_loss", "ent_coef_loss", "ent_coef", "cloning_mse")


@dataclass
class Cloning:
    """Behaviour cloning of the positive set inside SAC's actor loss: + weight · mean|Q| · MSE.

    `positives` returns the positives' states and [-1, 1] actions as tensors; `batch` of them are
    drawn with `rng` per step, unless demonstration replay already put positives in the minibatch.
    """

    weight: float
    positives: Callable[[], tuple[torch.Tensor, torch.Tensor]]
    batch: int
    rng: np.random.Generator
    losses: list[float] = field(default_factory=list)  # mean MSE per `train` call since the last `take_losses`

    def take_losses(self) -> float | None:
        """The mean cloning MSE since the last call (None if SAC took no actor step)."""
        losses, self.losses = self.losses, []
        return float(np.mean(losses)) if losses else None


class Stage2SAC(SAC):
    """SB3's SAC (learned entropy coefficient, target update every step) with an optional `cloning` term.

    Everything SB3 saves, loads and logs is SB3's own; `cloning` is set by the trainer after
    construction and is rebuilt, not saved, on resume.
    """

    cloning: Cloning | None = None

    def _setup_model(self) -> None:
        self.policy_kwargs["optimizer_kwargs"] = {**self.policy_kwargs.get("optimizer_kwargs", {}), "fused": True}
        super()._setup_model()
        if self.log_ent_coef is None or self.target_update_interval != 1 or self.batch_norm_stats:
            raise ValueError(
                "Stage2SAC implements SAC with ent_coef='auto', target_update_interval=1 and no batch norm"
            )
        self.ent_coef_optimizer = torch.optim.Adam([self.log_ent_coef], lr=self.lr_schedule(1), fused=True)
        self._critic_params = list(self.critic.parameters())
        self._target_params = list(self.critic_target.parameters())

    def _cloning_rows(self, batch_size: int) -> int:
        """How many rows at the end of each minibatch are demonstration transitions (0: none)."""
        buffer = self.replay_buffer
        return buffer.demo_count(batch_size) if isinstance(buffer, DemoReplayBuffer) else 0

    def _actor_pass(self, obs: torch.Tensor, batch_size: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """One actor pass: tanh(μ) of every row of `obs`; a ~ π(·|s) and log π(a|s) of its first `batch_size`."""
        mean, log_std, kwargs = self.actor.get_action_dist_params(obs)
        actions_pi, log_prob = self.actor.action_dist.log_prob_from_params(
            mean[:batch_size], log_std[:batch_size], **kwargs
        )
        return torch.tanh(mean), actions_pi, log_prob.reshape(-1, 1)

    def _critic_loss(self, data: ReplayBufferSamples, ent_coef: torch.Tensor) -> torch.Tensor:
        """SAC's soft Bellman error of every critic against the min of the target critics (of a random
        pair of them when there are more than two: REDQ's target)."""
        with torch.no_grad():
            next_actions, next_log_prob = self.actor.action_log_prob(data.next_observations)
            next_q = torch.cat(self.critic_target(data.next_observations, next_actions), dim=1)
            if next_q.shape[1] > 2:
                next_q = next_q[:, torch.randperm(next_q.shape[1])[:2]]
            next_q = next_q.min(dim=1, keepdim=True).values - ent_coef * next_log_prob.reshape(-1, 1)
            target_q = data.rewards + (1 - data.dones) * self.gamma * next_q
        return 0.5 * sum(F.mse_loss(q, target_q) for q in self.critic(data.observations, data.actions))

    def _actor_loss(
        self,
        obs: torch.Tensor,
        actions_pi: torch.Tensor,
        log_prob: torch.Tensor,
        ent_coef: torch.Tensor,
        cloned: torch.Tensor,
        targets: torch.Tensor,
        weight: float,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """SAC's actor loss + weight · mean|Q| · MSE(cloned, targets) (an empty clone adds nothing); and the MSE.

        Q is the min of the twin critics, or the mean of a larger ensemble (REDQ's actor objective)."""
        qs = torch.cat(self.critic(obs, actions_pi), dim=1)
        q = qs.min(dim=1, keepdim=True).values if qs.shape[1] == 2 else qs.mean(dim=1, keepdim=True)
        loss = (ent_coef * log_prob - q).mean()
        if not len(targets):
            return loss, torch.zeros(())
        mse = F.mse_loss(cloned, targets)
        return loss + weight * q.detach().abs().mean() * mse, mse

    def _cloning_batch(self, data: ReplayBufferSamples, demo_rows: int) -> tuple[torch.Tensor, torch.Tensor]:
        """The extra states the actor pass takes (maybe none), and the clone's target actions (maybe none)."""
        if self.cloning is None:
            return data.observations[:0], data.actions[:0]
        if demo_rows:  # the minibatch's own demonstration rows are positives
            return data.observations[:0], data.actions[-demo_rows:]
        states, targets = self.cloning.positives()  # positives drawn apart, through the same actor pass
        idx = torch.from_numpy(self.cloning.rng.integers(0, len(states), size=self.cloning.batch))
        return states[idx], targets[idx]

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        self.policy.set_training_mode(True)
        self._update_learning_rate([self.actor.optimizer, self.critic.optimizer, self.ent_coef_optimizer])
        demo_rows = self._cloning_rows(batch_size)
        weight = 0.0 if self.cloning is None else self.cloning.weight
        losses = []
        for _ in range(gradient_steps):
            data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)
            extra, targets = self._cloning_batch(data, demo_rows)
            obs = torch.cat([data.observations, extra]) if len(extra) else data.observations
            deterministic, actions_pi, log_prob = self._actor_pass(obs, batch_size)

            ent_coef = torch.exp(self.log_ent_coef.detach())
            ent_coef_loss = -(self.log_ent_coef * (log_prob.detach() + self.target_entropy)).mean()
            self.ent_coef_optimizer.zero_grad()
            ent_coef_loss.backward()
            self.ent_coef_optimizer.step()

            critic_loss = self._critic_loss(data, ent_coef)
            self.critic.optimizer.zero_grad()
            critic_loss.backward()
            self.critic.optimizer.step()

            cloned = deterministic[len(deterministic) - len(targets) :]
            actor_loss, mse = self._actor_loss(
                data.observations, actions_pi, log_prob, ent_coef, cloned, targets, weight
            )
            self.actor.optimizer.zero_grad()
            actor_loss.backward()
            self.actor.optimizer.step()

            with torch.no_grad():
                torch._foreach_lerp_(self._target_params, self._critic_params, self.tau)
            step = (actor_loss, critic_loss, ent_coef_loss, ent_coef[0], mse)
            losses.append(torch.stack([value.detach() for value in step]))
        self._n_updates += gradient_steps
        means = dict(zip(LOGGED, torch.stack(losses).mean(dim=0).tolist(), strict=True))
        if self.cloning is not None:
            self.cloning.losses.append(means["cloning_mse"])
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        for key in LOGGED[:4]:
            self.logger.record(f"train/{key}", means[key])
