"""Stage 2's SAC learner against SB3's own SAC: the same update, step for step."""

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3 import SAC

from hetero_il_ros.core.stage2.learner import Cloning, Stage2SAC

SETTINGS = {"learning_starts": 200, "batch_size": 64, "buffer_size": 2000, "policy_kwargs": {"net_arch": [32, 32]}}


def learner(cls, seed: int = 3):
    model = cls("MlpPolicy", gym.make("Hopper-v5"), seed=seed, device="cpu", verbose=0, **SETTINGS)
    model.learn(300, progress_bar=False)  # 200 random steps, then 100 updates
    return model


def test_without_cloning_it_is_sb3s_sac_update():
    sb3, ours = learner(SAC), learner(Stage2SAC)
    assert ours.actor.optimizer.defaults["fused"] and ours.critic.optimizer.defaults["fused"]
    # same seed, same random draws in the same order: only fused Adam's rounding differs
    for name, value in sb3.policy.state_dict().items():
        torch.testing.assert_close(ours.policy.state_dict()[name], value, rtol=1e-3, atol=1e-4, msg=name)
    torch.testing.assert_close(ours.log_ent_coef, sb3.log_ent_coef, rtol=1e-4, atol=1e-5)
    assert ours.logger.name_to_value["train/n_updates"] == sb3.logger.name_to_value["train/n_updates"] == 100


def test_cloning_pulls_the_deterministic_action_to_its_targets_and_logs_its_mse():
    model = learner(Stage2SAC)
    states = torch.as_tensor(model.replay_buffer.observations[:200, 0])
    targets = torch.full((200, 3), 0.5)
    model.cloning = Cloning(20.0, lambda: (states, targets), 64, np.random.default_rng(0))
    with torch.no_grad():
        before = torch.nn.functional.mse_loss(model.actor(states, deterministic=True), targets).item()
    model.train(200, batch_size=64)
    with torch.no_grad():
        after = torch.nn.functional.mse_loss(model.actor(states, deterministic=True), targets).item()
    assert after < 0.2 * before
    [logged] = model.cloning.losses
    assert after < logged < before and model.cloning.take_losses() == logged and model.cloning.take_losses() is None


@pytest.mark.parametrize("change", [{"ent_coef": 0.1}, {"target_update_interval": 2}])
def test_an_update_it_does_not_implement_is_refused(change):
    with pytest.raises(ValueError, match="ent_coef='auto', target_update_interval=1"):
        Stage2SAC("MlpPolicy", gym.make("Hopper-v5"), device="cpu", **change)


def test_an_ensemble_of_critics_takes_the_min_of_a_random_pair_as_target_and_its_mean_for_the_actor():
    """n_critics > 2 (REDQ): each critic regresses on the min of a random pair of target critics, drawn
    per update, and the actor follows the ensemble's mean Q; twin critics keep SAC's min of both."""
    settings = {**SETTINGS, "policy_kwargs": {"net_arch": [32, 32], "n_critics": 5}}
    model = Stage2SAC("MlpPolicy", gym.make("Hopper-v5"), seed=3, device="cpu", verbose=0, **settings)
    model.learn(300, progress_bar=False)
    assert len(model.critic.q_networks) == len(model.critic_target.q_networks) == 5
    data = model.replay_buffer.sample(64)
    ent_coef = torch.exp(model.log_ent_coef.detach())

    torch.manual_seed(7)
    with torch.no_grad():
        next_actions, next_log_prob = model.actor.action_log_prob(data.next_observations)
        pair = torch.randperm(5)[:2]
        next_q = torch.cat(model.critic_target(data.next_observations, next_actions), dim=1)[:, pair]
        target = data.rewards + (1 - data.dones) * model.gamma * (
            next_q.min(dim=1, keepdim=True).values - ent_coef * next_log_prob.reshape(-1, 1)
        )
        expected = 0.5 * sum(
            torch.nn.functional.mse_loss(q, target) for q in model.critic(data.observations, data.actions)
        )
    torch.manual_seed(7)
    with torch.no_grad():
        torch.testing.assert_close(model._critic_loss(data, ent_coef), expected)
    assert len(set(tuple(torch.randperm(5)[:2].tolist()) for _ in range(20))) > 1  # the pair is drawn anew

    with torch.no_grad():
        actions, log_prob = model.actor.action_log_prob(data.observations)
        loss, _ = model._actor_loss(
            data.observations, actions, log_prob.reshape(-1, 1), ent_coef, actions[:0], actions[:0], 0.0
        )
        mean_q = torch.cat(model.critic(data.observations, actions), dim=1).mean(dim=1, keepdim=True)
        torch.testing.assert_close(loss, (ent_coef * log_prob.reshape(-1, 1) - mean_q).mean())
