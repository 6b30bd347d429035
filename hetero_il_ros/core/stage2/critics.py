"""SAC with layer-normalised critics: the critic choice that makes demonstration replay work.

RLPD (Ball et al. 2023) found that sampling offline data beside the agent's makes SAC's critics
extrapolate wildly on actions the data never took, and that LayerNorm after each hidden layer
bounds that (a normalised feature vector keeps Q within the last layer's weight norm). SB3's
critic is a plain MLP; `LayerNormSACPolicy` is SB3's SAC policy with each critic rebuilt as
Linear -> LayerNorm -> ReLU per hidden layer, the actor left as it is (the snapshot format of
core.demonstrators reads only the actor).
"""

from __future__ import annotations

from stable_baselines3.common.policies import ContinuousCritic
from stable_baselines3.common.preprocessing import get_action_dim
from stable_baselines3.sac.policies import SACPolicy
from torch import nn


class LayerNormCritic(ContinuousCritic):
    """SB3's twin Q critic with LayerNorm after every hidden Linear layer."""

    def __init__(self, *, net_arch: list[int], features_dim: int, activation_fn: type[nn.Module] = nn.ReLU, **kwargs):
        super().__init__(net_arch=net_arch, features_dim=features_dim, activation_fn=activation_fn, **kwargs)
        inputs = features_dim + get_action_dim(self.action_space)
        self.q_networks = []
        for idx in range(self.n_critics):
            layers: list[nn.Module] = []
            width = inputs
            for hidden in net_arch:
                layers += [nn.Linear(width, hidden), nn.LayerNorm(hidden), activation_fn()]
                width = hidden
            q_net = nn.Sequential(*layers, nn.Linear(width, 1))
            self.add_module(f"qf{idx}", q_net)  # replaces the plain MLP registered under the same name
            self.q_networks.append(q_net)


class LayerNormSACPolicy(SACPolicy):
    """SB3's SACPolicy ("MlpPolicy") whose critics (and target critics) are LayerNormCritic."""

    def make_critic(self, features_extractor=None) -> ContinuousCritic:
        critic_kwargs = self._update_features_extractor(self.critic_kwargs, features_extractor)
        return LayerNormCritic(**critic_kwargs).to(self.device)
