"""Stage 1 (Algorithm 1): EM over a surrogate demonstrator classifier, with random restarts,
the expertise dispersion criterion and the optimality alignment criterion.

M-step: train f through the transition layer T to predict which demonstrator produced (s, a).
E-step (every `e_step_every` epochs): re-estimate each demonstrator's expertise from f.
Three E-steps are offered:
  hard      — the paper's: alpha_i = fraction of D_i with f > 0.5;
  soft      — alpha_i = mean of f over D_i;
  posterior — the Bayes-consistent one: f is calibrated to the prior a', so convert it to each
              demonstrator's own prior, r = a_i o / (a_i o + 1 - a_i) with o = f/(1-f)·(1-a')/a',
              and solve alpha_i = mean(r) for alpha_i (a fixed point; true alpha is one);
  hybrid    — hard until the last `posterior_steps` E-steps, then posterior: hard finds the basin
              (posterior alone drifts outwards from a random start), posterior removes hard's bias.

Pooling (`pool="episode"`, see core/pooling.py): the last `pool_steps` E-steps and the per-sample
labels use f's log-odds averaged over each sample's episode, when the fleet records episodes; f
itself stays a per-sample model (Stage 2 scores single pairs with it). Earlier E-steps label
samples alone: pooling from the start, while f is barely trained, drove every α̂ of the low-expertise
fleets to 0 (all restarts refused, BENCHMARKS.md).

Beyond the paper's dispersion criterion, each restart must show on held-out samples that f
predicts the demonstrator better than the priors mu do (a t-test on the per-sample log-likelihood
gain). A homogeneous fleet fails it however the random init spreads alpha: the paper's variance
test alone accepts spurious dispersion left over from the initialisation. Restarts are ranked by
that held-out gain, not by training loss.
Which is the default is decided by measurement (bench/stage1), not by taste.
"""

from __future__ import annotations

import hashlib
import json
import time
import warnings
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from hetero_il_ros.core.alignment import (
    AlignmentOutcome,
    AlignmentQuery,
    AlignmentStatus,
    QueryCallback,
    decide,
    select_queries,
)
from hetero_il_ros.core.atomic import atomic_write, atomic_write_text
from hetero_il_ros.core.components import components_loss, log_posteriors
from hetero_il_ros.core.dataset import FleetDataset
from hetero_il_ros.core.errors import NotIdentifiableError
from hetero_il_ros.core.pooling import homogeneity_evidence, pool_fleet
from hetero_il_ros.core.scoring_model import ScoringModel
from hetero_il_ros.core.stage1_config import Stage1Config
from hetero_il_ros.core.transition import log_transition, surrogate_loss
from hetero_il_ros.core.workers import default_workers, run_jobs

# auto keeps the paper's model when its held-out gain is at least this share of the consensus
# classifier's: then one shared π_sub explains who recorded what as well as an unconstrained model
ADEQUACY = 0.9


@dataclass(frozen=True)
class Stage1Progress:
    restart: int  # 0-based
    restarts: int
    epoch: int  # 1-based, within the restart
    epochs: int
    loss: float
    alpha: np.ndarray
    dispersion: float
    eta_s: float


@dataclass
class RestartResult:
    restart: int
    seed: int
    alpha_init: np.ndarray
    alpha: np.ndarray
    loss_curve: list[float]
    alpha_trajectory: list[list[float]]
    dispersion: float
    accepted: bool
    reason: str
    seconds: float
    heldout_gain: float  # nats per held-out sample gained over predicting by the priors (nan: no holdout)
    heldout_t: float  # that gain in standard errors
    state_dict: dict[str, torch.Tensor] = field(repr=False)
    sigma: np.ndarray | None = None  # components: each demonstrator's share of the shared suboptimal component

    def __post_init__(self) -> None:
        self.alpha_init, self.alpha = np.asarray(self.alpha_init, float), np.asarray(self.alpha, float)
        self.sigma = 1.0 - self.alpha if self.sigma is None else np.asarray(self.sigma, float)

    def summary(self) -> dict:
        """Diagnostics as plain JSON-able values (no weights)."""
        return {
            "restart": self.restart,
            "seed": self.seed,
            "alpha_init": self.alpha_init.tolist(),
            "alpha": self.alpha.tolist(),
            "sigma": self.sigma.tolist(),
            "loss_curve": self.loss_curve,
            "alpha_trajectory": self.alpha_trajectory,
            "dispersion": self.dispersion,
            "accepted": self.accepted,
            "reason": self.reason,
            "seconds": self.seconds,
            "heldout_gain": self.heldout_gain,
            "heldout_t": self.heldout_t,
        }


@dataclass
class Stage1Result:
    ids: list[str]
    alpha: np.ndarray  # aligned with ids, after the alignment criterion
    model: ScoringModel
    scores: list[np.ndarray]  # each accepted sample's optimality: f, pooled over its episode if `pooled`
    restarts: list[RestartResult]
    selected: int
    alignment: AlignmentOutcome
    config: Stage1Config
    timing: dict[str, float]
    dropped: dict[str, int]
    pooled: bool = False  # scores and E-steps pooled f over episodes
    homogeneity: float | None = None  # nats/sample for whole-episode skill over per-sample (pooling.py)
    model_choice: dict | None = None  # model "auto": which model was kept, and the evidence
    sigma: np.ndarray | None = None  # the alternative's share per demonstrator (paper: 1 - alpha)
    alt_scores: list[np.ndarray] | None = None  # each sample's posterior of that alternative

    def __post_init__(self) -> None:
        if self.sigma is None:
            self.sigma = 1.0 - self.alpha
        if self.alt_scores is None:
            self.alt_scores = [1.0 - s for s in self.scores]

    def alignment_queries(self, dataset: FleetDataset, n: int | None = None) -> list[AlignmentQuery]:
        """The samples to show an expert; seeded by the run's seed so a rerun asks the same ones."""
        n = self.config.n_queries if n is None else n
        return select_queries(dataset, self.scores, n, np.random.default_rng(self.config.seed))

    def apply_alignment(self, outcome: AlignmentOutcome) -> None:
        """Record the expert's verdict; on a majority inversion what was called optimal trades places with
        its alternative (the paper's model: alpha -> 1 - alpha, f -> 1 - f) in f, alpha and every score."""
        if outcome.flipped and self.model.head == "consensus":
            # π* is what the operators share: there is no alternative to call optimal instead
            outcome = AlignmentOutcome(AlignmentStatus.INCONSISTENT, outcome.queries, outcome.label_correct)
        if outcome.flipped:
            self.model.flip()
            self.alpha, self.sigma = self.sigma, self.alpha
            self.scores, self.alt_scores = self.alt_scores, self.scores
        self.alignment = outcome

    def pooling_advice(self) -> str | None:
        """A warning when the recordings contradict the pooling choice (homogeneity evidence), else None."""
        h = self.homogeneity
        if h is None:
            return None
        if self.pooled and h < 0:
            return (
                f"skill looks mixed inside episodes: scoring each sample apart explains the recordings better "
                f"by {-h:.3f} nats/sample, so pooling over episodes may bias the expertise; if operators change "
                "skill within an episode, rerun with pool = sample"
            )
        if not self.pooled and h > 0:
            return (
                f"skill looks constant within episodes (by {h:.3f} nats/sample): pool = episode would label "
                "ambiguous samples by their episode and estimate expertise more accurately"
            )
        return None

    def expertise(self) -> dict[str, float]:
        return dict(zip(self.ids, map(float, self.alpha), strict=False))

    def metadata(self) -> dict:
        """What a saved model needs beside its weights to be interpreted and trusted."""
        return {
            "demonstrators": self.ids,
            "alpha": self.alpha.tolist(),
            "model": self.config.model,
            "model_choice": self.model_choice,
            "alternative_share": self.sigma.tolist(),
            "alpha_prime": self.config.alpha_prime,
            "e_step": self.config.e_step,
            "pooled": self.pooled,
            "homogeneity": self.homogeneity,
            "selected_restart": self.selected,
            "alignment": self.alignment.status,
            # the queries as asked (scores and labels before any flip) and the answers given
            "alignment_queries": [
                {
                    "demonstrator_id": q.demonstrator_id,
                    "index": int(q.index),
                    "score": float(q.score),
                    "predicted_optimal": bool(q.predicted_optimal),
                }
                for q in self.alignment.queries
            ],
            "alignment_answers": [bool(a) for a in self.alignment.label_correct],
            "config": asdict(self.config),
            "restarts": [r.summary() for r in self.restarts],
            "timing": self.timing,
            "dropped_nonfinite": self.dropped,
        }


def e_step(scores: list[np.ndarray], alpha: np.ndarray, mode: str, alpha_prime: float = 0.5) -> np.ndarray:
    """New expertise estimates from f's scores on each demonstrator's samples."""
    if mode == "hard":
        return np.array([float((s > 0.5).mean()) for s in scores])
    if mode == "soft":
        return np.array([float(s.mean()) for s in scores])
    new = np.empty(len(scores))
    for i, s in enumerate(scores):
        x = np.clip(s.astype(np.float64), 1e-6, 1 - 1e-6)
        odds = x / (1 - x) * (1 - alpha_prime) / alpha_prime
        a = float(np.clip(alpha[i], 1e-3, 1 - 1e-3))
        for _ in range(500):
            a_next = float(np.mean(a * odds / (a * odds + 1 - a)))
            if abs(a_next - a) < 1e-9:
                break
            a = a_next
        new[i] = a_next
    return new


def m_step_epoch(
    model: ScoringModel,
    opt: torch.optim.Optimizer,
    x: torch.Tensor,
    z: torch.Tensor,
    alpha: torch.Tensor,
    mu: torch.Tensor,
    config: Stage1Config,
    gen: torch.Generator,
    sigma: torch.Tensor | None = None,
) -> float:
    """One pass of minibatch descent on the surrogate risk (Eq. 6, or the components model's); returns its mean.

    `sigma`: the components model's shared-suboptimal shares (default 1 - alpha, the paper's case).

    Samples stay where they are (host memory, or a memmap) and only one minibatch at a time
    moves to the device, so the fleet's size is bounded by host memory, not the device's.
    """
    model.train()
    perm = torch.randperm(len(x), generator=gen)
    total = 0.0
    for start in range(0, len(perm), config.batch_size):
        idx = perm[start : start + config.batch_size]
        xb, zb = x[idx].to(config.device), z[idx].to(config.device)
        if config.model == "components":
            loss = components_loss(model.raw(xb), zb, alpha, 1.0 - alpha if sigma is None else sigma, mu, config.occam)
        else:
            loss = surrogate_loss(model(xb), zb, alpha, mu, config.alpha_prime)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        total += loss.item() * len(idx)
    model.eval()
    return total / len(perm)


def train_scoring_model(
    dataset: FleetDataset, alpha: np.ndarray, config: Stage1Config = Stage1Config()
) -> ScoringModel:
    """Algorithm 3: the paper's f from the surrogate risk with expertise known and fixed (no E-step)."""
    config = replace(config, model="paper")
    x, z = dataset.features()
    torch.manual_seed(config.seed)
    gen = torch.Generator().manual_seed(config.seed)
    model = _new_model(dataset, x, config)
    opt = torch.optim.Adam(model.parameters(), lr=config.lr)
    alpha_t = torch.as_tensor(alpha, dtype=torch.float32, device=config.device)
    mu = _priors(dataset, config)
    for _ in range(config.epochs):
        m_step_epoch(model, opt, torch.from_numpy(x), torch.from_numpy(z), alpha_t, mu, config, gen)
    return model


def _new_model(dataset: FleetDataset, x: np.ndarray, config: Stage1Config) -> ScoringModel:
    outputs = {"paper": 1, "components": len(dataset) + 2, "consensus": len(dataset)}[config.model]
    model = ScoringModel(dataset.state_dim, dataset.action_dim, config.hidden, outputs, config.model)
    model.set_normalisation(x)
    return model.to(config.device)


def _priors(dataset: FleetDataset, config: Stage1Config) -> torch.Tensor:
    """mu_i = |D_i| / |D|."""
    return torch.as_tensor(dataset.sizes / dataset.num_samples, dtype=torch.float32, device=config.device)


def fit_stage1(
    dataset: FleetDataset,
    config: Stage1Config = Stage1Config(),
    query: QueryCallback | None = None,
    progress: Callable[[Stage1Progress], None] | None = None,
    cache_dir: str | Path | None = None,
) -> Stage1Result:
    """Run R restarts of Algorithm 1, keep the dispersed ones, pick one, align it with the expert.

    `cache_dir`, when given, keeps every finished restart so a rerun with the same fleet and
    settings loads it instead of training it again.
    """
    started = time.monotonic()
    return _align(_fit(dataset, config, progress, cache_dir, started), dataset, query, config, started)


def _fit(
    dataset: FleetDataset,
    config: Stage1Config,
    progress: Callable[[Stage1Progress], None] | None,
    cache_dir: str | Path | None,
    started: float,
) -> Stage1Result:
    if config.model == "auto":
        return _fit_auto(dataset, config, progress, cache_dir, started)
    if config.model == "consensus":
        from hetero_il_ros.core.stage1_consensus import fit_consensus  # it builds on this module

        return fit_consensus(dataset, config, progress, started)
    return _fit_em(dataset, config, progress, cache_dir, started)


def _fit_auto(
    dataset: FleetDataset,
    config: Stage1Config,
    progress: Callable[[Stage1Progress], None] | None,
    cache_dir: str | Path | None,
    started: float,
) -> Stage1Result:
    """Both the paper's model and the consensus model; the paper's is kept where it is adequate.

    Adequate: its held-out gain (nats per sample by which it predicts who recorded a sample better
    than the priors) is at least ADEQUACY x the cross-fitted classifier's, which assumes nothing
    about how operators fail. Where operators fail each their own way the paper's one-dimensional
    model falls far short of that, and the consensus model is kept. A model that refuses the fleet
    (not identifiable) is out; both refusing is a refusal.
    """
    from hetero_il_ros.core.stage1_consensus import fit_consensus

    fits: dict[str, Stage1Result | NotIdentifiableError] = {}
    for name in ("paper", "consensus"):
        cfg = replace(config, model=name)
        try:
            fits[name] = (
                fit_consensus(dataset, cfg, progress, started)
                if name == "consensus"
                else _fit_em(dataset, cfg, progress, cache_dir, started)
            )
        except NotIdentifiableError as err:
            fits[name] = err
    usable = {k: v for k, v in fits.items() if isinstance(v, Stage1Result)}
    if not usable:
        raise NotIdentifiableError(f"neither model identifies this fleet. The paper's model: {fits['paper']}")
    gains = {k: float(v.restarts[v.selected].heldout_gain) for k, v in usable.items()}
    if len(usable) == 1:
        chosen = next(iter(usable))
        reason = f"the other model refused the fleet: {fits['consensus' if chosen == 'paper' else 'paper']}"
    else:
        adequate = gains["paper"] >= ADEQUACY * gains["consensus"]
        chosen = "paper" if adequate else "consensus"
        reason = (
            f"the paper's model gains {gains['paper']:.4f} nats/sample on held-out samples, the unconstrained "
            f"classifier {gains['consensus']:.4f}: "
            + ("one shared suboptimal behaviour explains the fleet" if adequate else "operators fail in their own ways")
        )
    result = usable[chosen]
    result.model_choice = {"chosen": chosen, "heldout_gain": gains, "reason": reason}
    return result


def _fit_em(
    dataset: FleetDataset,
    config: Stage1Config,
    progress: Callable[[Stage1Progress], None] | None,
    cache_dir: str | Path | None,
    started: float,
) -> Stage1Result:
    """R restarts of Algorithm 1 (the paper's T, or the components model), the best accepted one."""
    x, _ = dataset.features()
    mu = _priors(dataset, config)
    heldout = _holdout_mask(dataset, config)
    cache = _RestartCache(cache_dir, _fingerprint(dataset, config)) if cache_dir is not None else None

    found = {r: cache.load(r) if cache else None for r in range(config.restarts)}
    todo = [r for r, res in found.items() if res is None]
    epochs_done = [0]

    def on_epoch(event: tuple[int, int, float, np.ndarray]) -> None:
        r, epoch, loss, alpha = event
        epochs_done[0] += 1
        if progress is not None:
            done = epochs_done[0] / config.epochs
            eta = (time.monotonic() - started) / done * (len(todo) - done)
            progress(Stage1Progress(r, config.restarts, epoch, config.epochs, loss, alpha, float(np.var(alpha)), eta))

    workers = config.workers or default_workers(len(todo))
    jobs = [(r, dataset, x, heldout, mu, config) for r in todo]
    for result in run_jobs(_restart_job, jobs, workers, on_epoch):
        if cache:
            cache.store(result)
        found[result.restart] = result
    results = [found[r] for r in range(config.restarts)]
    train_s = time.monotonic() - started

    accepted = accepted_restarts(results)
    # the best fit among the accepted: on held-out data when there is some, else on the training data
    best = max(accepted, key=lambda res: -res.loss_curve[-1] if np.isnan(res.heldout_gain) else res.heldout_gain)
    model, raw, scores, alt_scores = restart_scores(best, dataset, x, config)
    alpha = best.alpha.copy()
    pooled = config.pool != "sample" and dataset.has_episodes
    priors = alpha if config.model == "components" else config.alpha_prime

    result = Stage1Result(
        dataset.ids,
        alpha,
        model,
        scores,
        results,
        best.restart,
        AlignmentOutcome(AlignmentStatus.NOT_REQUESTED),
        config,
        {"train_s": train_s, "restart_s": [res.seconds for res in results]},
        dataset.dropped,
        pooled,
        homogeneity_evidence(raw, [d.episodes for d in dataset], priors) if dataset.has_episodes else None,
        sigma=best.sigma.copy(),
        alt_scores=alt_scores,
    )
    return result


def _align(
    result: Stage1Result, dataset: FleetDataset, query: QueryCallback | None, config: Stage1Config, started: float
) -> Stage1Result:
    """Ask the expert (when there is one) and record the verdict and the total time."""
    if query is not None and config.n_queries > 0:
        t_align = time.monotonic()
        queries = result.alignment_queries(dataset, config.n_queries)
        result.apply_alignment(decide(queries, query(queries)))
        result.timing["alignment_s"] = time.monotonic() - t_align
    result.timing["total_s"] = time.monotonic() - started
    return result


def accepted_restarts(results: list[RestartResult]) -> list[RestartResult]:
    """The restarts that passed both checks; NotIdentifiableError, with every restart's reason, when none did."""
    accepted = [res for res in results if res.accepted]
    if not accepted:
        details = "; ".join(f"restart {res.restart}: {res.reason}" for res in results)
        raise NotIdentifiableError(
            f"all {len(results)} EM restarts failed: their expertise estimates collapsed or f predicted nothing "
            f"on held-out samples ({details}). The fleet looks homogeneous: with every operator equally "
            "skilled, expertise is not identifiable. Add demonstrators of visibly different skill, or lower "
            "dispersion_eps / min_heldout_t (hetero-il --dispersion-eps / --min-heldout-t, or the scorer's "
            "parameters of those names) if small differences are expected."
        )
    return accepted


def restart_scores(
    result: RestartResult, dataset: FleetDataset, x: np.ndarray, config: Stage1Config
) -> tuple[ScoringModel, list[np.ndarray], list[np.ndarray], list[np.ndarray]]:
    """A restart's f; its per-sample scores per demonstrator; those scores as labelled (pooled as
    configured); and the labelled posteriors of the alternative to optimal (what a flip makes optimal)."""
    model = _new_model(dataset, x, config)
    model.load_state_dict(result.state_dict)
    model.eval()
    mu = _priors(dataset, config)
    opt, alt = posteriors(model, x, _labels(dataset), result.alpha, result.sigma, mu, config)
    raw = dataset.split(opt)
    calibration = (result.alpha, result.sigma) if config.model == "components" else (config.alpha_prime,) * 2
    return (
        model,
        raw,
        pool_fleet(raw, dataset, config.pool, calibration[0]),
        pool_fleet(dataset.split(alt), dataset, config.pool, calibration[1]),
    )


def _labels(dataset: FleetDataset) -> np.ndarray:
    return np.repeat(np.arange(len(dataset)), dataset.sizes)


@torch.no_grad()
def posteriors(
    model: ScoringModel,
    x: np.ndarray,
    z: np.ndarray,
    alpha: np.ndarray,
    sigma: np.ndarray,
    mu: torch.Tensor,
    config: Stage1Config,
) -> tuple[np.ndarray, np.ndarray]:
    """Each sample's score and that of the alternative to optimal.

    The paper's model scores (s, a) alone: f and 1 - f. The components model scores a sample given
    who recorded it: the posteriors of `optimal` and `shared` (an own component is never optimal).
    """
    if config.model != "components":
        f = model.score(x)
        return f, 1.0 - f
    a = torch.as_tensor(alpha, dtype=torch.float32, device=config.device)
    sg = torch.as_tensor(sigma, dtype=torch.float32, device=config.device)
    opt, alt = np.empty(len(x), np.float32), np.empty(len(x), np.float32)
    for start in range(0, len(x), 65_536):
        xb = torch.as_tensor(x[start : start + 65_536], device=config.device)
        zb = torch.as_tensor(z[start : start + 65_536], device=config.device)
        _, log_opt, log_alt = log_posteriors(model.raw(xb), zb, a, sg, mu)
        opt[start : start + len(xb)] = log_opt.exp().cpu().numpy()
        alt[start : start + len(xb)] = log_alt.exp().cpu().numpy()
    return opt, alt


def _restart_job(
    r: int,
    dataset: FleetDataset,
    x: np.ndarray,
    heldout: np.ndarray,
    mu: torch.Tensor,
    config: Stage1Config,
    report: Callable[[tuple[int, int, float, np.ndarray]], None],
) -> RestartResult:
    """One restart as a job of core/workers.py: its epochs are reported as (restart, epoch, loss, alpha)."""
    return _run_restart(r, dataset, x, heldout, mu, config, lambda e, loss, a: report((r, e, loss, a)))


def _run_restart(
    r: int,
    dataset: FleetDataset,
    x: np.ndarray,
    heldout: np.ndarray,
    mu: torch.Tensor,
    config: Stage1Config,
    on_epoch: Callable[[int, float, np.ndarray], None],
) -> RestartResult:
    """One run of Algorithm 1 from a random expertise initialisation."""
    t0 = time.monotonic()
    seed = config.seed * 1000 + r
    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    z = _labels(dataset)
    x_t, z_t = torch.from_numpy(x[~heldout]), torch.from_numpy(z[~heldout])
    model = _new_model(dataset, x, config)
    opt = torch.optim.Adam(model.parameters(), lr=config.lr)
    alpha = rng.uniform(*config.alpha_init, size=len(dataset))
    alpha_init = alpha.copy()
    sigma = 1.0 - alpha  # components start as the paper's model: no operator-specific share yet
    losses: list[float] = []
    trajectory: list[list[float]] = [alpha.tolist()]
    n_e_steps = config.epochs // config.e_step_every
    for epoch in range(1, config.epochs + 1):
        alpha_t = torch.as_tensor(alpha, dtype=torch.float32, device=config.device)
        sigma_t = torch.as_tensor(sigma, dtype=torch.float32, device=config.device)
        losses.append(m_step_epoch(model, opt, x_t, z_t, alpha_t, mu, config, gen, sigma_t))
        if epoch % config.e_step_every == 0:
            k = epoch // config.e_step_every  # this E-step's number, from 1
            pool = config.pool if k > n_e_steps - config.pool_steps else "sample"
            if config.model == "components":
                alpha, sigma = _components_e_step(model, x, z, alpha, sigma, mu, dataset, pool, config)
            else:
                mode = config.e_step
                if mode == "hybrid":
                    mode = "posterior" if k > n_e_steps - config.posterior_steps else "hard"
                scores = pool_fleet(dataset.split(model.score(x)), dataset, pool, config.alpha_prime)
                alpha = e_step(scores, alpha, mode, config.alpha_prime)
                sigma = 1.0 - alpha
            trajectory.append(alpha.tolist())
        on_epoch(epoch, losses[-1], alpha.copy())
    alpha_t = torch.as_tensor(alpha, dtype=torch.float32, device=config.device)
    sigma_t = torch.as_tensor(sigma, dtype=torch.float32, device=config.device)
    gain, t_stat = _heldout_gain(model, x[heldout], z[heldout], alpha_t, sigma_t, mu, config)
    dispersion = float(np.var(alpha))
    checks = [
        (dispersion > config.dispersion_eps, f"Var(alpha) = {dispersion:.3g} vs eps = {config.dispersion_eps:g}"),
    ]
    if heldout.any():
        checks.append(
            (
                t_stat > config.min_heldout_t,
                f"held-out gain {gain:.2e} nats/sample, t = {t_stat:.1f} vs {config.min_heldout_t:g}",
            )
        )
    accepted = all(ok for ok, _ in checks)
    reason = "; ".join(("ok: " if ok else "FAILED: ") + text for ok, text in checks)
    state = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
    return RestartResult(
        r,
        seed,
        alpha_init,
        alpha,
        losses,
        trajectory,
        dispersion,
        accepted,
        reason,
        time.monotonic() - t0,
        gain,
        t_stat,
        state,
        sigma,
    )


def _components_e_step(
    model: ScoringModel,
    x: np.ndarray,
    z: np.ndarray,
    alpha: np.ndarray,
    sigma: np.ndarray,
    mu: torch.Tensor,
    dataset: FleetDataset,
    pool: str,
    config: Stage1Config,
) -> tuple[np.ndarray, np.ndarray]:
    """New (alpha, sigma): each demonstrator's mean posterior of `optimal` and of `shared`."""
    opt, alt = posteriors(model, x, z, alpha, sigma, mu, config)
    new_alpha = np.array([float(s.mean()) for s in pool_fleet(dataset.split(opt), dataset, pool, alpha)])
    new_sigma = np.array([float(s.mean()) for s in pool_fleet(dataset.split(alt), dataset, pool, sigma)])
    return new_alpha, np.minimum(new_sigma, 1.0 - new_alpha)


@torch.no_grad()
def _heldout_gain(
    model: ScoringModel,
    x: np.ndarray,
    z: np.ndarray,
    alpha: torch.Tensor,
    sigma: torch.Tensor,
    mu: torch.Tensor,
    config: Stage1Config,
) -> tuple[float, float]:
    """Mean log-likelihood gain of the model of z over the priors on held-out samples, and its t statistic."""
    if len(x) < 2:
        return float("nan"), float("nan")
    gains = []
    for start in range(0, len(x), 65_536):
        xb = torch.as_tensor(x[start : start + 65_536], device=config.device)
        zb = torch.as_tensor(z[start : start + 65_536], device=config.device)
        if config.model == "components":
            logp = log_posteriors(model.raw(xb), zb, alpha, sigma, mu)[0]
        else:
            logp = log_transition(model(xb), alpha, mu, config.alpha_prime).gather(1, zb.unsqueeze(1)).squeeze(1)
        gains.append((logp - torch.log(mu[zb])).cpu().numpy())
    g = np.concatenate(gains).astype(np.float64)
    return float(g.mean()), float(g.mean() / (g.std(ddof=1) / np.sqrt(len(g)) + 1e-12))


def _holdout_mask(dataset: FleetDataset, config: Stage1Config) -> np.ndarray:
    """The same held-out rows for every restart: a seeded fraction of each demonstrator."""
    rng = np.random.default_rng(config.seed + 7919)
    mask = np.zeros(dataset.num_samples, bool)
    if config.holdout <= 0:
        return mask
    for start, n in zip(dataset.offsets()[:-1], dataset.sizes, strict=True):
        k = min(n - 1, max(1, int(config.holdout * n)))
        mask[start + rng.choice(n, size=k, replace=False)] = True
    return mask


def _fingerprint(dataset: FleetDataset, config: Stage1Config) -> str:
    h = hashlib.sha256(dataset.digest().encode())
    h.update(json.dumps(config.fingerprint_fields(), sort_keys=True).encode())
    h.update(torch.__version__.encode())
    return h.hexdigest()


class _RestartCache:
    """Finished restarts on disk, valid only for the exact fleet and settings that made them."""

    def __init__(self, directory: str | Path, fingerprint: str):
        self.dir = Path(directory)
        self.fingerprint = fingerprint

    def _paths(self, r: int) -> tuple[Path, Path]:
        return self.dir / f"restart_{r}.safetensors", self.dir / f"restart_{r}.json"

    def load(self, r: int) -> RestartResult | None:
        """Restart r as stored, or None: absent, made for other inputs, or damaged. A damaged entry
        (truncated, garbled) is deleted with a warning, so the restart is trained again and stored whole."""
        weights, meta_path = self._paths(r)
        if not (weights.is_file() and meta_path.is_file()):
            return None
        try:
            meta = json.loads(meta_path.read_text())
            if meta.get("fingerprint") != self.fingerprint:
                return None
            s = meta["summary"]
            arrays = {"alpha_init": np.array(s["alpha_init"]), "alpha": np.array(s["alpha"])}
            return RestartResult(**{**s, **arrays}, state_dict=load_file(str(weights)))
        except Exception as err:  # json, safetensors and a changed summary each raise their own types
            warnings.warn(
                f"restart cache entry {weights} is damaged ({type(err).__name__}: {err}): discarded, restart {r} "
                "is trained again",
                stacklevel=2,
            )
            weights.unlink(missing_ok=True)
            meta_path.unlink(missing_ok=True)
            return None

    def store(self, result: RestartResult) -> None:
        weights, meta_path = self._paths(result.restart)
        atomic_write(weights, lambda tmp: save_file(result.state_dict, tmp))
        atomic_write_text(meta_path, json.dumps({"fingerprint": self.fingerprint, "summary": result.summary()}))
