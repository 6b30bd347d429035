"""Stage 1 for fleets whose operators are each bad in their own way: the optimal behaviour is the
one every operator shares.

Let q(s, a) = P(z | s, a) be an honest classifier of who recorded a sample (out-of-fold: each
sample is scored by a copy that never saw it, then temperature-calibrated). Where a sample is π*'s,
every operator could have recorded it, in proportion to how much π* each recorded:
    q(s, a) = W,  W_i = α_i n_i / Σ_j α_j n_j.
Where a sample is operator k's own failure — a novice's states, a lag, a bias, noise: each
operator's own — only k records it and q(s, a) ≈ e_k. In general q = λ W + Σ_k β_k e_k, and the
largest share of π* a sample can hold is
    λ_W(s, a) = min_i q_i(s, a) / W_i,
so the posterior that sample (s, a) of operator i is π*'s is r_i = λ_W W_i / q_i, and operator i's
explained optimal fraction is α_i(W) = mean of r_i over D_i (pooled over episodes as configured).

Which W? At the true W every operator's π* samples are wholly explained; at any other interior W
every α_i(W) shrinks by the factor (W_i / W_i*) / max_j (W_j / W_j*), so
    F(W) = Σ_i log(α_i(W) + δ)
is largest at the true W, and a vertex (one operator's own failure taken for "shared") gives every
other operator α = 0, the worst F. F is maximised over the simplex by gradient ascent from several
random starts. Unlike the paper's transition layer this assumes nothing about what the failures
look like — only that π* is what they have in common; the price is that a failure mode *shared* by
several operators is counted as partly optimal (the paper's own construction: use the paper's model
there, core/em.py chooses by measurement).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

DELTA = 0.01  # keeps log α finite for an operator with no π* samples at all
SEARCH_SAMPLES = 4000  # the ascent on W (m numbers) reads a random subset of this many samples: enough, and fast
_EPS = 1e-6


@dataclass
class ConsensusFit:
    starts: list[dict]  # every start of the search: its initial W, final W, α_i(W) and F(W) (single samples)
    best: int  # the start of the highest F
    alpha: np.ndarray  # α_i(W) of the best start, from posteriors pooled over episodes


def calibrate_temperature(logits: np.ndarray, z: np.ndarray) -> float:
    """The temperature T minimising the NLL of softmax(logits / T) against z (a 1-D search on log T)."""
    lt = torch.as_tensor(logits, dtype=torch.float64)
    zt = torch.as_tensor(z, dtype=torch.int64)
    grid = np.exp(np.linspace(np.log(0.25), np.log(8.0), 61))
    nll = [float(torch.nn.functional.cross_entropy(lt / t, zt)) for t in grid]
    return float(grid[int(np.argmin(nll))])


def posteriors(q: np.ndarray, z: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """r = λ_W W_z / q_z for every sample: the probability that it is π*'s, given who recorded it."""
    w = np.clip(weights, _EPS, None)
    lam = np.minimum((q / w).min(axis=1), 1.0)
    qz = np.clip(q[np.arange(len(z)), z], _EPS, None)
    return np.clip(lam * w[z] / qz, 0.0, 1.0)


def shared_share(q: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """λ_W: each sample's largest possible share of the behaviour every operator shares (f for Stage 2)."""
    return np.minimum((q / np.clip(weights, _EPS, None)).min(axis=1), 1.0)


def fit_weights(
    q: np.ndarray,
    z: np.ndarray,
    sizes: np.ndarray,
    pool,
    starts: int,
    rng: np.random.Generator,
    steps: int = 200,
    lr: float = 0.08,
) -> ConsensusFit:
    """Maximise F(W) (module docstring) from `starts` random W at once; `pool(r)` pools a sample vector over episodes.

    The ascent uses single-sample posteriors of at most SEARCH_SAMPLES samples; each start's final W
    is then scored on every sample, and the best one's α recomputed with pooled posteriors (pooling
    is the expensive part, and only the kept W needs it).
    """
    m = q.shape[1]
    rows = np.sort(rng.choice(len(z), size=min(len(z), SEARCH_SAMPLES), replace=False))
    qt = torch.as_tensor(q[rows], dtype=torch.float64)
    zt = torch.as_tensor(z[rows], dtype=torch.int64)
    q_own = qt[torch.arange(len(zt)), zt].clamp_min(_EPS)
    n = torch.bincount(zt, minlength=m).to(torch.float64).clamp_min(1.0)
    init = np.vstack([sizes / sizes.sum()] + [rng.dirichlet(np.ones(m)) for _ in range(starts - 1)])
    theta = torch.tensor(np.log(init), dtype=torch.float64, requires_grad=True)  # (starts, m)
    opt = torch.optim.Adam([theta], lr=lr)
    for _ in range(steps):
        w = torch.softmax(theta, dim=1)
        lam = (qt.unsqueeze(0) / w.unsqueeze(1)).min(dim=2).values.clamp(max=1.0)  # (starts, N)
        r = (lam * w[:, zt] / q_own).clamp(0.0, 1.0)
        alpha = torch.zeros(starts, m, dtype=torch.float64).index_add(1, zt, r) / n
        loss = -torch.log(alpha + DELTA).sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
    runs = []
    for start, w in zip(init, torch.softmax(theta, dim=1).detach().numpy(), strict=True):
        alpha = _explained(q, z, sizes, w, lambda r: r)
        runs.append(
            {
                "init": start.tolist(),
                "weights": w.tolist(),
                "alpha": alpha.tolist(),
                "objective": float(np.log(alpha + DELTA).sum()),
            }
        )
    best = max(range(len(runs)), key=lambda i: runs[i]["objective"])
    return ConsensusFit(runs, best, _explained(q, z, sizes, np.array(runs[best]["weights"]), pool))


def _explained(q: np.ndarray, z: np.ndarray, sizes: np.ndarray, weights: np.ndarray, pool) -> np.ndarray:
    r = pool(posteriors(q, z, weights))
    return np.bincount(z, weights=r, minlength=len(sizes)) / sizes
