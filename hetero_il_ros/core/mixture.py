"""Stage 1 for operators whose skill lapses inside episodes: how each operator acts in the same state.

Each operator i's actions are a mixture of the behaviour every operator shares and its own:
    p(a | s, i) = α_i N(a; μ*(s), σ*²) + (1 - α_i) N(a; μ_i(s), σ_i²),
μ* one network for the whole fleet (π*: what the operators have in common), μ_i operator i's own
alternative (its failure: a checkpoint, a bias, a lag, noise), diagonal σ per component. EM: the
E-step's posterior that a sample is π*'s is smoothed along its episode by the two-state skill chain of
core/pooling.py (persistence chosen by likelihood, so lapses of tens of steps and whole-episode skill
are both covered); the M-step fits both components to those weights for a few epochs.

Why this and not the classifier of who recorded a sample (core/consensus.py): when skill lapses, an
operator's good steps are taken in states its own failures led it into, so a classifier that sees the
states attributes them to that operator alone and calls them failures (α̂ 0.05-0.2 against 0.1-0.9 on a
lapsing Hopper fleet). Here only the action given the state decides.

Why single Gaussians for the alternatives: with a free density per operator, α = 0 explains each
operator alone best. One Gaussian per operator and state cannot hold both π*'s action and a failure,
so the shared component keeps the actions the operators have in common. The same reason makes the
shared component absorb a failure every operator shares (the paper's construction): that fleet is the
paper's model's (core/em.py).

Cross-fitting (`folds` > 1): the shared component is several heads, each trained on the samples of
some operators and judging the others' (core/stage1_mixture.py, `cross_fit_plan`). One shared network
is free in states only one operator visits, and there it can take that operator's failure for π*
(a constant bias whose lapses lead the robot away); a head that never saw those samples measures them
against π* as the other operators show it. It is also worse wherever an operator's good steps lie in
states nobody else visits, so it gives a rival, not the fit.

The first start is r = 0.5 everywhere, which needs no other model. A start from the consensus
model's posteriors instead of it was worse on a per-operator low-level fleet of whole episodes (0.12
against 0.005: it locked an alternative onto π* steps the consensus fit had handed it), so it is
added beside the flat start, not put in its place, and only where auto fits the mixture (fleets
whose skill lapses inside episodes; core/stage1_mixture.py says what it gained there).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from hetero_il_ros.core.optimiser import adam
from hetero_il_ros.core.pooling import markov_pool
from hetero_il_ros.core.precision import training_precision
from hetero_il_ros.core.scoring_model import robust_scale

LR = 1e-3  # Adam on both components: the Gaussian likelihood needs larger steps than the classifiers' 1e-4
BATCH = 512
EPOCHS_PER_E_STEP = 2  # M-step epochs between E-steps
MIN_LOG_STD = -5.0  # σ floor (normalised units): a component cannot shrink onto single samples
_CLIP = 30.0


class MixturePolicy(nn.Module):
    """μ*(s), σ* shared; μ_i(s), σ_i for each of `operators` operators; inputs normalised by buffers.

    With `folds` > 1 the shared component is that many heads: operator i's samples train head i % folds
    and are judged by the next head, which never saw them (cross-fitting, see `fit_mixture`)."""

    def __init__(self, state_dim: int, action_dim: int, operators: int, hidden: tuple[int, ...], folds: int = 1):
        super().__init__()
        self.operators, self.action_dim, self.folds = operators, action_dim, folds
        self.shared = _mlp(state_dim, hidden, action_dim * folds)
        self.own = _mlp(state_dim, hidden, action_dim * operators)
        self.shared_log_std = nn.Parameter(torch.zeros(folds, action_dim))
        self.own_log_std = nn.Parameter(torch.zeros(operators, action_dim))
        for name, dim in (("s", state_dim), ("a", action_dim)):
            self.register_buffer(f"{name}_center", torch.zeros(dim))
            self.register_buffer(f"{name}_scale", torch.ones(dim))

    def set_normalisation(self, states: np.ndarray, actions: np.ndarray) -> None:
        for name, x in (("s", states), ("a", actions)):
            center, scale = robust_scale(x)
            getattr(self, f"{name}_center").copy_(torch.as_tensor(center, dtype=torch.float32))
            getattr(self, f"{name}_scale").copy_(torch.as_tensor(scale, dtype=torch.float32))

    def head(self, z: torch.Tensor, judge: bool) -> torch.Tensor:
        """Per row, the shared head its operator trains (`judge` False) or is judged by (True)."""
        return (z + int(judge)) % self.folds

    def shared_mean(self, s: torch.Tensor, z: torch.Tensor, judge: bool = True) -> torch.Tensor:
        """μ*(s) per row in action units, from the head that judges the row's operator z (or, with
        `judge` False, the one it trains): what the fit takes π* to do in that operator's states."""
        return self._shared_mean(self._normalised(s), self.head(z, judge)) * self.a_scale + self.a_center

    def _normalised(self, s: torch.Tensor) -> torch.Tensor:
        return ((s - self.s_center) / self.s_scale).clamp(-10, 10)

    def _shared_mean(self, s: torch.Tensor, head: torch.Tensor) -> torch.Tensor:
        """μ*(s) in normalised units from each row's `head`, s normalised."""
        return self.shared(s).float().view(-1, self.folds, self.action_dim)[torch.arange(len(head)), head]

    def log_likelihoods(
        self, s: torch.Tensor, a: torch.Tensor, z: torch.Tensor, judge: bool = True
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """log N(a; μ*(s), σ*²) and log N(a; μ_z(s), σ_z²) per row (normalised units, constants dropped),
        in float32 even when the networks computed in bfloat16 (core/precision.py); μ* from the head
        that judges each row's operator, or with `judge` False the one it trains."""
        s = self._normalised(s)
        a = (a - self.a_center) / self.a_scale
        head = self.head(z, judge)
        mu_own = self.own(s).float().view(-1, self.operators, self.action_dim)[torch.arange(len(z)), z]
        mu_shared = self._shared_mean(s, head)
        shared_ls = self.shared_log_std[head].clamp_min(MIN_LOG_STD)
        own_ls = self.own_log_std[z].clamp_min(MIN_LOG_STD)
        shared = (-0.5 * ((a - mu_shared) / shared_ls.exp()) ** 2 - shared_ls).sum(-1)
        own = (-0.5 * ((a - mu_own) / own_ls.exp()) ** 2 - own_ls).sum(-1)
        return shared, own


def _mlp(d_in: int, hidden: tuple[int, ...], d_out: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for width in hidden:
        layers += [nn.Linear(d_in, width), nn.ReLU()]
        d_in = width
    return nn.Sequential(*layers, nn.Linear(d_in, d_out))


@dataclass
class MixtureFit:
    alpha: np.ndarray  # per operator, the mean posterior of its samples
    posteriors: list[np.ndarray]  # per operator, each sample's smoothed P(π*)
    persistence: float  # the skill chain's persistence the last E-step chose (0: none)
    heldout_gain: float  # nats per held-out sample the shared component adds to the alternatives alone
    heldout_t: float
    heldout_loglik: float  # mean log p(a | s, operator) of the held-out samples
    loss_curve: list[float]
    alpha_trajectory: list[list[float]]
    policy: MixturePolicy


def fit_mixture(
    states: list[np.ndarray],
    actions: list[np.ndarray],
    episodes: list[np.ndarray] | None,
    heldout: np.ndarray,
    epochs: int,
    hidden: tuple[int, ...],
    seed: int,
    report: Callable[[int, float, np.ndarray], None] = lambda epoch, loss, alpha: None,
    start: np.ndarray | None = None,
    precision: str = "auto",
    folds: int = 1,
) -> MixtureFit:
    """EM of the module docstring on each operator's (states, actions); `episodes` (None: none recorded)
    for the skill chain; `heldout` (all rows, in operator order) rows the M-step never trains on, for
    the held-out gain; `report(epoch, loss, alpha)` after every epoch.

    `start`: each sample's P(π*) to begin from (default 0.5 everywhere). The first M-step then fits the
    shared component to it and every alternative to all of its operator's samples, so an alternative
    that a previous fit had settled on π*'s steps starts afresh from its operator's whole behaviour.
    `precision`: the M-step's arithmetic (core/precision.py); the E-steps are float32."""
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    sizes = np.array([len(s) for s in states])
    s_all = torch.as_tensor(np.concatenate(states), dtype=torch.float32)
    a_all = torch.as_tensor(np.concatenate(actions), dtype=torch.float32)
    z_all = torch.as_tensor(np.repeat(np.arange(len(sizes)), sizes))
    policy = MixturePolicy(s_all.shape[1], a_all.shape[1], len(sizes), hidden, folds)
    policy.set_normalisation(s_all[~torch.as_tensor(heldout)].numpy(), a_all[~torch.as_tensor(heldout)].numpy())
    opt = adam(policy.parameters(), LR)
    train = torch.as_tensor(np.flatnonzero(~heldout))
    r = np.full(len(z_all), 0.5) if start is None else np.asarray(start, np.float64)
    own_weight = None if start is None else torch.ones(len(z_all))
    alpha = np.full(len(sizes), 0.5)
    losses, trajectory, persistence = [], [], 0.0
    for epoch in range(1, epochs + 1):
        weight = torch.as_tensor(r, dtype=torch.float32)
        other = 1 - weight if own_weight is None else own_weight
        total = 0.0
        for idx in train[torch.randperm(len(train), generator=gen)].split(BATCH):
            with training_precision(precision):
                shared, own = policy.log_likelihoods(s_all[idx], a_all[idx], z_all[idx], judge=False)
            loss = -(weight[idx] * shared + other[idx] * own).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total += loss.item() * len(idx)
        losses.append(total / len(train))
        if epoch % EPOCHS_PER_E_STEP == 0 or epoch == epochs:
            alpha = np.clip(np.bincount(z_all.numpy(), weights=r) / sizes, 1e-3, 1 - 1e-3)
            raw = _posteriors(policy, s_all, a_all, z_all, alpha)
            r, persistence = _smooth(raw, sizes, episodes, alpha)
            own_weight = None
            alpha = np.bincount(z_all.numpy(), weights=r) / sizes
        trajectory.append(alpha.tolist())
        report(epoch, losses[-1], alpha)
    gain, t_stat, loglik = _heldout(policy, s_all, a_all, z_all, alpha, heldout)
    split = np.cumsum(sizes)[:-1]
    return MixtureFit(
        alpha,
        np.split(r.astype(np.float32), split),
        persistence,
        gain,
        t_stat,
        loglik,
        losses,
        trajectory,
        policy,
    )


@torch.no_grad()
def _log_likelihoods(policy: MixturePolicy, s, a, z) -> tuple[np.ndarray, np.ndarray]:
    shared, own = policy.log_likelihoods(s, a, z)
    return shared.double().numpy(), own.double().numpy()


def _log_odds(policy: MixturePolicy, s, a, z) -> np.ndarray:
    shared, own = _log_likelihoods(policy, s, a, z)
    return shared - own


def _posteriors(policy, s, a, z, alpha: np.ndarray) -> np.ndarray:
    prior = alpha[z.numpy()]
    odds = np.clip(_log_odds(policy, s, a, z) + np.log(prior / (1 - prior)), -_CLIP, _CLIP)
    return 1.0 / (1.0 + np.exp(-odds))


def _smooth(raw: np.ndarray, sizes: np.ndarray, episodes, alpha: np.ndarray) -> tuple[np.ndarray, float]:
    """The posteriors smoothed along each episode by the skill chain, and its persistence; as is without episodes."""
    if episodes is None:
        return raw, 0.0
    pooled, persistence = markov_pool(np.split(raw, np.cumsum(sizes)[:-1]), episodes, alpha)
    return np.concatenate(pooled).astype(np.float64), persistence


def _heldout(policy, s, a, z, alpha: np.ndarray, heldout: np.ndarray) -> tuple[float, float, float]:
    """On held-out rows: the mean of log(1 - α + α N*/N_z), what the shared component adds (nats), its t,
    and the mean log-likelihood of the mixture (normalised units, constants dropped)."""
    rows = np.flatnonzero(heldout)
    if len(rows) < 2:
        return float("nan"), float("nan"), float("nan")
    idx = torch.as_tensor(rows)
    shared, own = _log_likelihoods(policy, s[idx], a[idx], z[idx])
    llr = np.clip(shared - own, -_CLIP, _CLIP)
    prior = alpha[z[idx].numpy()]
    gains = np.logaddexp(np.log1p(-prior), np.log(prior) + llr)
    gain = float(gains.mean())
    loglik = float((gains + own).mean())
    return gain, float(gain / (gains.std(ddof=1) / np.sqrt(len(gains)) + 1e-12)), loglik
