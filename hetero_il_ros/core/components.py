"""Stage 1's model for fleets whose operators are each bad in their own way.

The paper's transition layer T assumes one suboptimal policy shared by every operator: a sample
is either optimal or "the" suboptimal kind, and which operator recorded it depends only on that.
Real operators fail differently (a novice, a shaky hand, a lag, a bias), and under T a behaviour
that only one operator shows looks "rare, so optimal-ish" or drags α̂ to 0 or 1.

Here each sample has a latent component c: `optimal` (π*, the one behaviour every operator
shares), `shared` (a suboptimal behaviour common to all, the paper's π_sub), or `own_j` (the
suboptimal behaviour of operator j alone). Given c, who recorded the sample does not depend on
(s, a):
    P(z = i | optimal) = α_i n_i / Σ_j α_j n_j     P(z = i | shared) = σ_i n_i / Σ_j σ_j n_j
    P(z = i | own_j)   = [i = j]
and the network gives h(s, a) = P(c | s, a) (ScoringModel with m + 2 outputs), so
    P(z = i | s, a) = h_opt W_i + h_shared V_i + h_own_i.
The paper's model is the case h_own = 0 (with σ = 1 - α). The optimal component is identified as
the one behaviour whose samples are spread over all operators in proportion to α_i n_i: where
every operator acts alike, f cannot tell who recorded a sample, and that confusion *is* the
signal. An operator-specific behaviour can be explained as `own` without any cost in likelihood,
so the likelihood of z alone cannot say how much of a region shared by several operators is
"shared" rather than a sum of coincident "own" parts; a small Occam term, `occam` x log P(c is a
shared component | s, a), settles it for the shared explanation. Its cost is a bias of about
`occam` x W_i on the optimal posterior of an own sample: negligible next to the gain.

E-step: α_i = the mean posterior of `optimal` over D_i, σ_i that of `shared` (responsibilities of
the latent-class model, not the paper's hard 0.5 cut).
"""

from __future__ import annotations

import torch

WEIGHT_FLOOR = 1e-4  # α and σ are floored here so that every log weight is finite

OPTIMAL, SHARED, OWN = 0, 1, 2  # component indices: own_j is OWN + j


def _log_weights(share: torch.Tensor, mu: torch.Tensor) -> torch.Tensor:
    w = share.clamp(WEIGHT_FLOOR, 1.0) * mu
    return torch.log(w) - torch.log(w.sum())


def log_posteriors(
    raw: torch.Tensor, z: torch.Tensor, alpha: torch.Tensor, sigma: torch.Tensor, mu: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """log P(z | s, a), and the log posteriors of `optimal` and `shared` given (s, a, z); each (B,).

    `raw` (B, m + 2) are the component logits, z (B,) the demonstrator indices.
    """
    log_h = torch.log_softmax(raw, dim=-1)
    log_opt = log_h[:, OPTIMAL] + _log_weights(alpha, mu)[z]
    log_shared = log_h[:, SHARED] + _log_weights(sigma, mu)[z]
    log_own = log_h[:, OWN:].gather(1, z.unsqueeze(1)).squeeze(1)
    log_p = torch.logsumexp(torch.stack([log_opt, log_shared, log_own]), dim=0)
    return log_p, log_opt - log_p, log_shared - log_p


def components_loss(
    raw: torch.Tensor, z: torch.Tensor, alpha: torch.Tensor, sigma: torch.Tensor, mu: torch.Tensor, occam: float
) -> torch.Tensor:
    """Mean negative log-likelihood of the demonstrator, minus the Occam term (see the module docstring)."""
    log_p, _, _ = log_posteriors(raw, z, alpha, sigma, mu)
    log_h = torch.log_softmax(raw, dim=-1)
    shared_explanation = torch.logsumexp(log_h[:, :OWN], dim=-1)
    return -(log_p + occam * shared_explanation).mean()
