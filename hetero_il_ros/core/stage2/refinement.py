"""Refining f while the agent learns (Sec. 3.3.1): Eq. 8 as intended — the printed signs are loose.

    minimise  L_demo
            + w_agent · BCE(f(s', a') -> 0)                       agent-matching penalty, (s', a') ~ D_π
            + w_mixup · BCE(f(λx + (1 - λ)x') -> λ),  λ ~ U(0, 1)   mixup, x ~ positives, x' ~ D_π

L_demo is the surrogate loss through T over all of D with the Stage 1 α̂ (reward_model=scoring),
or GAIL's BCE(f(positives) -> 1) (reward_model=gail). The positives are D_opt for scoring and the
GAIL demonstrations otherwise; in the mixup the positive side counts as label 1, so a point λ of
the way from an agent sample to a positive one has target λ.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from hetero_il_ros.core.optimiser import adam
from hetero_il_ros.core.precision import training_precision
from hetero_il_ros.core.scoring_model import ScoringModel
from hetero_il_ros.core.stage2.config import Stage2Config
from hetero_il_ros.core.transition import surrogate_loss


@dataclass(frozen=True)
class RefinementLosses:
    """Means over one iteration's updates of f."""

    demo: float
    agent: float
    mixup: float
    total: float


def agent_penalty(model: ScoringModel, agent_x: torch.Tensor) -> torch.Tensor:
    """BCE towards 0 on agent samples: -log(1 - f)."""
    logit = model.logit(agent_x)
    return F.binary_cross_entropy_with_logits(logit, torch.zeros_like(logit))


def positive_loss(model: ScoringModel, positive_x: torch.Tensor) -> torch.Tensor:
    """BCE towards 1 on demonstrations (GAIL's discriminator term): -log f."""
    logit = model.logit(positive_x)
    return F.binary_cross_entropy_with_logits(logit, torch.ones_like(logit))


def mixup_loss(model: ScoringModel, positive_x: torch.Tensor, agent_x: torch.Tensor, lam: torch.Tensor) -> torch.Tensor:
    """BCE of f(λx + (1 - λ)x') against the soft label λ (the positive side counts as 1)."""
    mixed = lam.unsqueeze(-1) * positive_x + (1.0 - lam.unsqueeze(-1)) * agent_x
    return F.binary_cross_entropy_with_logits(model.logit(mixed), lam)


def wgail_weights(logit: np.ndarray, log_pi: np.ndarray, beta: float) -> np.ndarray:
    """WGAIL's importance weights (f/(1 - f) · π(a|s))^(1/(β + 1)), normalised to mean 1.

    Wang et al. (2021) write (1/σ(D) - 1) with D -> 1 on agent samples; here f -> 1 on
    demonstrations, so that ratio is f/(1 - f) = exp(logit). Computed in log space.
    """
    u = (np.asarray(logit, np.float64) + np.asarray(log_pi, np.float64)) / (beta + 1.0)
    w = np.exp(u - u.max())
    return w / w.mean()


def sample_indices(pool: np.ndarray, weights: np.ndarray | None, n: int, rng: np.random.Generator) -> np.ndarray:
    """n draws from `pool`, uniform or in proportion to `weights` (which align with `pool`)."""
    if weights is None:
        return pool[rng.integers(0, len(pool), size=n)]
    cdf = np.cumsum(weights)
    picks = np.searchsorted(cdf, rng.random(n) * cdf[-1], side="right")
    return pool[np.minimum(picks, len(pool) - 1)]


class Refiner:
    """Adam on Eq. 8; the optimiser persists across iterations (and is checkpointed)."""

    def __init__(
        self,
        model: ScoringModel,
        x: np.ndarray,
        z: np.ndarray,
        alpha: np.ndarray | None,
        mu: np.ndarray,
        config: Stage2Config,
    ):
        self.model, self.config = model, config
        self.x, self.z = torch.from_numpy(x), torch.from_numpy(z)
        self.alpha = None if alpha is None else torch.as_tensor(alpha, dtype=torch.float32)
        self.mu = torch.as_tensor(mu, dtype=torch.float32)
        self.optimizer = adam(model.parameters(), config.f_lr)

    def update(
        self, agent_x: np.ndarray, positives: np.ndarray, weights: np.ndarray | None, rng: np.random.Generator
    ) -> RefinementLosses:
        """config.f_steps minibatch updates; every minibatch index and λ comes from `rng`."""
        cfg, agent = self.config, torch.as_tensor(agent_x, dtype=torch.float32)
        totals = np.zeros(4)
        self.model.train()
        for _ in range(cfg.f_steps):
            pos = self.x[sample_indices(positives, weights, cfg.f_batch, rng)]
            agent_batch = agent[rng.integers(0, len(agent), size=cfg.f_batch)]
            mix_agent = agent[rng.integers(0, len(agent), size=cfg.f_batch)]
            lam = torch.from_numpy(rng.random(cfg.f_batch, dtype=np.float32))
            with training_precision(cfg.f_precision):
                if cfg.reward_model == "scoring":
                    idx = rng.integers(0, len(self.x), size=cfg.f_batch)
                    demo = surrogate_loss(self.model(self.x[idx]), self.z[idx], self.alpha, self.mu, cfg.alpha_prime)
                else:
                    demo = positive_loss(self.model, pos)
                penalty = agent_penalty(self.model, agent_batch)
                mix = mixup_loss(self.model, pos, mix_agent, lam)
            total = demo + cfg.agent_weight * penalty + cfg.mixup_weight * mix
            self.optimizer.zero_grad(set_to_none=True)
            total.backward()
            self.optimizer.step()
            totals += [demo.item(), penalty.item(), mix.item(), total.item()]
        self.model.eval()
        return RefinementLosses(*(totals / cfg.f_steps).tolist())
