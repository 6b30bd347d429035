"""The transition layer T of Eq. 5: from the optimality score f to demonstrator-class probabilities.

T_i(x) = mu_i[(a_i - a')x + a'(1 - a_i)] / sum_j mu_j[(a_j - a')x + a'(1 - a_j)]

It is P(demonstrator = i | s, a) when x is the probability that (s, a) is optimal under a prior a'.
"""

from __future__ import annotations

import torch

ALPHA_CLIP = 1e-4  # keeps every numerator of T positive, so log T is finite even for a = 0 or 1


def transition(x: torch.Tensor, alpha: torch.Tensor, mu: torch.Tensor, alpha_prime: float = 0.5) -> torch.Tensor:
    """T(x) for scores x (B,), expertise alpha (m,) and priors mu (m,): class probabilities (B, m)."""
    return torch.exp(log_transition(x, alpha, mu, alpha_prime))


def log_transition(x: torch.Tensor, alpha: torch.Tensor, mu: torch.Tensor, alpha_prime: float = 0.5) -> torch.Tensor:
    alpha = alpha.clamp(ALPHA_CLIP, 1.0 - ALPHA_CLIP)
    num = mu * ((alpha - alpha_prime) * x.unsqueeze(-1) + alpha_prime * (1.0 - alpha))
    log_num = torch.log(num.clamp_min(1e-30))
    return log_num - torch.logsumexp(log_num, dim=-1, keepdim=True)


def surrogate_loss(
    x: torch.Tensor, z: torch.Tensor, alpha: torch.Tensor, mu: torch.Tensor, alpha_prime: float = 0.5
) -> torch.Tensor:
    """Mean cross-entropy of T(f(s, a)) against the demonstrator index z (Eq. 6)."""
    logp = log_transition(x, alpha, mu, alpha_prime)
    return -logp.gather(1, z.unsqueeze(1)).mean()
