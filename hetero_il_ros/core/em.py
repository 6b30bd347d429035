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
fleets to 0 (all restarts refused).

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
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from hetero_il_ros.core.alignment import AlignmentOutcome, AlignmentStatus, QueryCallback, decide
from hetero_il_ros.core.atomic import atomic_write, atomic_write_text
from hetero_il_ros.core.components import components_loss, log_posteriors
from hetero_il_ros.core.dataset import FleetDataset
from hetero_il_ros.core.errors import NotIdentifiableError
from hetero_il_ros.core.optimiser import adam
from hetero_il_ros.core.pooling import homogeneity_evidence, pool_fleet
from hetero_il_ros.core.scoring_model import ScoringModel
from hetero_il_ros.core.stage1_base import (
    Plan,
    RestartResult,
    Rival,
    Stage1Progress,
    Stage1Result,
    acceptance,
    accepted_restarts,
    dispersion_check,
    heldout_check,
    new_classifier,
    tagged_job,
    train_epoch,
)
from hetero_il_ros.core.stage1_config import LAPSE_EVIDENCE, Stage1Config
from hetero_il_ros.core.stage1_consensus import consensus_plan
from hetero_il_ros.core.stage1_mixture import cross_fit_plan, mixture_plan
from hetero_il_ros.core.transition import log_transition, surrogate_loss
from hetero_il_ros.core.trust import MAX_RESTART_SPREAD, all_or_nothing, assess, restart_range
from hetero_il_ros.core.workers import default_workers, run_jobs

# auto keeps the paper's model when its held-out gain is at least this share of the consensus
# classifier's: then one shared π_sub explains who recorded what as well as an unconstrained model
ADEQUACY = 0.9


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
    """

    def loss_of(xb: torch.Tensor, zb: torch.Tensor) -> torch.Tensor:
        if config.model == "components":
            return components_loss(model.raw(xb), zb, alpha, 1.0 - alpha if sigma is None else sigma, mu, config.occam)
        return surrogate_loss(model(xb), zb, alpha, mu, config.alpha_prime)

    loss = train_epoch(model, opt, x, z, config, gen, loss_of)
    model.eval()
    return loss


def train_scoring_model(
    dataset: FleetDataset, alpha: np.ndarray, config: Stage1Config = Stage1Config()
) -> ScoringModel:
    """Algorithm 3: the paper's f from the surrogate risk with expertise known and fixed (no E-step)."""
    config = replace(config, model="paper")
    x, z = dataset.features()
    torch.manual_seed(config.seed)
    gen = torch.Generator().manual_seed(config.seed)
    model = new_classifier(dataset, x, config)
    opt = adam(model.parameters(), config.lr)
    alpha_t = torch.as_tensor(alpha, dtype=torch.float32, device=config.device)
    mu = _priors(dataset, config)
    for _ in range(config.epochs):
        m_step_epoch(model, opt, torch.from_numpy(x), torch.from_numpy(z), alpha_t, mu, config, gen)
    return model


def _priors(dataset: FleetDataset, config: Stage1Config) -> torch.Tensor:
    """mu_i = |D_i| / |D|."""
    return torch.as_tensor(dataset.sizes / dataset.num_samples, dtype=torch.float32, device=config.device)


def fit_stage1(
    dataset: FleetDataset,
    config: Stage1Config = Stage1Config(),
    query: QueryCallback | None = None,
    progress: Callable[[Stage1Progress], None] | None = None,
    cache_dir: str | Path | None = None,
    expert: bool | None = None,
) -> Stage1Result:
    """Run R restarts of Algorithm 1, keep the dispersed ones, pick one, align it with the expert.

    `cache_dir`, when given, keeps every finished restart so a rerun with the same fleet and
    settings loads it instead of training it again. `expert`: whether someone will answer the
    alignment query (default: when `query` is given); auto then fits a rival to an untrusted
    consensus or paper fit, for the answers to weigh against it (core/rival.py).
    """
    started = time.monotonic()
    expert = query is not None if expert is None else expert
    fit = _fit(dataset, config, progress, cache_dir, started, expert and config.n_queries > 0)
    return _align(fit, dataset, query, config, started)


def _fit(
    dataset: FleetDataset,
    config: Stage1Config,
    progress: Callable[[Stage1Progress], None] | None,
    cache_dir: str | Path | None,
    started: float,
    rival: bool = False,
) -> Stage1Result:
    """Train the configured model (for auto: both, their jobs side by side in one pool) and finish it;
    `rival` (an expert will answer): a rival fit beside a consensus or paper fit the trust verdict does
    not trust (`_rival`) and beside every mixture fit (`_cross_fit`), for the answers to weigh against it."""
    if config.model != "auto":
        plan = _plan(dataset, config, cache_dir)
        outputs = _train(dataset, [plan], config, progress, started)[0]
        result = plan.finish(outputs, time.monotonic() - started)
        return _cross_fit(dataset, config, result, progress, started) if rival and config.model == "mixture" else result
    plans = [_plan(dataset, replace(config, model=name), cache_dir) for name in ("paper", "consensus")]
    outputs = _train(dataset, plans, config, progress, started)
    train_s = time.monotonic() - started
    fits: dict[str, Stage1Result | NotIdentifiableError] = {}
    for plan, out in zip(plans, outputs, strict=True):
        try:
            fits[plan.name] = plan.finish(out, train_s)
        except NotIdentifiableError as err:
            fits[plan.name] = err
    chosen = _choose(fits)
    lapsing = chosen.homogeneity is not None and chosen.homogeneity <= -LAPSE_EVIDENCE
    if chosen.config.model == "consensus" and lapsing:
        return _lapses(dataset, config, chosen, progress, started, rival)
    if rival:
        _rival(dataset, config, chosen, progress, started)
    return chosen


def _rival(
    dataset: FleetDataset,
    config: Stage1Config,
    kept: Stage1Result,
    progress: Callable[[Stage1Progress], None] | None,
    started: float,
) -> None:
    """auto, when the fit it keeps (the consensus model's or the paper's) is not trusted and an expert
    will answer: the mixture model's fit of the fleet as its rival (Stage1Result.rival), for the answers
    to weigh against it per operator (core/rival.py). Its flat start, as the choice was measured; a
    refusal leaves no rival.

    The paper's fit too: on small fleets of whole episodes (Walker2d, 6 x 1500, identifiable-separate)
    auto kept it on 3 of 10, where the consensus model refused the fleet or its classifier gained next
    to nothing on held-out episodes, with α̂ 1.00 on operators of 0.10-0.90 (error 0.27-0.36), while the
    mixture model's fit of the same fleets was off by 0.03-0.10 (bench/stage1_trust.py --samples 1500,
    bench/results/issue12/small_separate/). A trusted fit is left alone: on the paper's own
    construction, where its fits are right, the trust verdict seldom doubts them.
    """
    verdict = assess(kept, dataset)
    if verdict.trusted:
        return
    name = kept.config.model
    plan = mixture_plan(dataset, replace(config, model="mixture"))
    outputs = _train(dataset, [plan], config, progress, started)[0]
    try:
        mixture = plan.finish(outputs, time.monotonic() - started)
        kept.rival = Rival((name, "mixture"), mixture.alpha, mixture.scores, mixture)
        why = f"the {name} fit is not trusted: the mixture fit is its rival, and the expert's answers weigh the two"
    except NotIdentifiableError as err:
        why = f"the {name} fit is not trusted, and its rival, the mixture fit, refused the fleet: {err}"
    kept.model_choice = {**(kept.model_choice or {}), "rival": why}
    kept.timing["train_s"] = time.monotonic() - started


def _lapses(
    dataset: FleetDataset,
    config: Stage1Config,
    consensus: Stage1Result,
    progress: Callable[[Stage1Progress], None] | None,
    started: float,
    rival: bool = False,
) -> Stage1Result:
    """auto, when the consensus fit's own evidence says skill switches inside episodes: the mixture model
    (with its cross-fitted rival where `rival`, `_cross_fit`).

    The consensus classifier sees states, and a lapsing operator's good steps lie in states its own
    failures led it into, so there its α̂ fall far short. Measured (bench/stage1.py, lapses, L = 20):
    on 19 lapsing fleets of four tasks (evidence, pooling.homogeneity_evidence, -0.53 to -0.21
    nats/sample) the mean α error was 0.26 without the mixture and 0.20 with it, better on 12; the
    expert's answers can still bring the consensus fit back (Stage1Result.aligned), which made it
    0.17, and the mixture's third start, from the consensus fit's posteriors, 0.091 (20 fleets).
    On fleets of whole-episode skill the evidence was never below -0.034, hence LAPSE_EVIDENCE.
    A refusal by the mixture model keeps the consensus fit.
    """
    plan = mixture_plan(dataset, replace(config, model="mixture"), start=consensus.scores)
    outputs = _train(dataset, [plan], config, progress, started)[0]
    reason = (
        f"skill switches inside episodes (evidence {consensus.homogeneity:.3f} nats/sample, below "
        f"-{LAPSE_EVIDENCE:g}): the mixture model judges each operator by its actions in a state"
    )
    choice = {**consensus.model_choice, "evidence_within_episodes": consensus.homogeneity}
    try:
        result = plan.finish(outputs, time.monotonic() - started)
    except NotIdentifiableError as err:
        consensus.model_choice = {**choice, "mixture_refused": str(err)}
        return consensus
    result.model_choice = {**choice, "chosen": "mixture", "reason": reason}
    result.replaced = consensus
    return _cross_fit(dataset, config, result, progress, started) if rival else result


def _cross_fit(
    dataset: FleetDataset,
    config: Stage1Config,
    result: Stage1Result,
    progress: Callable[[Stage1Progress], None] | None,
    started: float,
) -> Stage1Result:
    """A mixture fit an expert will answer for: the same EM cross-fitted from its posteriors as its
    rival where the two part (stage1_mixture.cross_fit_plan), said in its model choice."""
    plan = cross_fit_plan(dataset, config, result)
    result = plan.finish(_train(dataset, [plan], config, progress, started)[0], time.monotonic() - started)
    if result.rival is not None:
        result.model_choice = {
            **(result.model_choice or {}),
            "rival": "the mixture fit cross-fitted (each operator judged by a shared head its samples never "
            "trained) parts from the fit kept: it is that fit's rival, for the expert's answers to weigh against "
            "it operator by operator",
        }
    return result


def _plan(dataset: FleetDataset, config: Stage1Config, cache_dir: str | Path | None) -> Plan:
    if config.model == "consensus":
        return consensus_plan(dataset, config)
    if config.model == "mixture":
        return mixture_plan(dataset, config)
    return _em_plan(dataset, config, cache_dir)


def _train(
    dataset: FleetDataset,
    plans: list[Plan],
    config: Stage1Config,
    progress: Callable[[Stage1Progress], None] | None,
    started: float,
) -> list[list]:
    """Every plan's jobs in one pool of worker processes; each plan's outputs, in its jobs' order.

    One pool, not one per model: auto's 5 restarts and 3 classifier folds are 8 jobs of about the
    same length, which two workers finish in 4 rounds where two pools in turn take 3 + 2.
    """
    total = sum(p.fits for p in plans) * config.epochs
    done = [0]
    nan_alpha = np.full(len(dataset), np.nan)

    def on_event(event: tuple[int, tuple]) -> None:
        which, (unit, epoch, loss, *alpha) = event
        done[0] += 1
        if progress is not None:
            a = alpha[0] if alpha else nan_alpha
            eta = (time.monotonic() - started) / done[0] * (total - done[0])
            plan = plans[which]
            progress(Stage1Progress(unit, plan.units, epoch, config.epochs, loss, a, float(np.var(a)), eta, plan.name))

    jobs = [(i, plan.fn, job) for i, plan in enumerate(plans) for job in plan.jobs]
    results = run_jobs(tagged_job, jobs, config.workers or default_workers(len(jobs)), on_event)
    outputs: list[list] = [[] for _ in plans]
    for (i, _, _), out in zip(jobs, results, strict=True):
        outputs[i].append(out)
    return outputs


def _choose(fits: dict[str, Stage1Result | NotIdentifiableError]) -> Stage1Result:
    """auto: the paper's model where it is adequate, else the consensus model (which `_lapses` may
    then replace by the mixture model).

    Adequate: its held-out gain (nats per sample by which it predicts who recorded a sample better
    than the priors) is at least ADEQUACY x the cross-fitted classifier's, which assumes nothing
    about how operators fail. Where operators fail each their own way the paper's one-dimensional
    model falls far short of that, and the consensus model is kept. The paper's model is also not
    adequate when its accepted restarts disagree (on some operator by more than the trust verdict's
    MAX_RESTART_SPREAD): on per-operator fleets of whole-episode skill its gain passed the first test
    while its restarts parted by 0.4-1.0 and its α̂ were off by 0.16-0.51, where the consensus model
    was off by 0.04 (Hopper, bench/stage1_trust.py identifiable-separate). Nor when it puts every
    operator at 0 or 1 (trust.all_or_nothing) and the consensus fit does not: a one-dimensional
    model that found only who recorded what, as on a lapsing Swimmer fleet where its α̂ 0, 0, 1, 1, 1, 1
    stood against 0.10-0.89 while its gain passed. A model that refuses the fleet (not identifiable)
    is out; both refusing is a refusal.
    """
    usable = {k: v for k, v in fits.items() if isinstance(v, Stage1Result)}
    if not usable:
        raise NotIdentifiableError(f"neither model identifies this fleet. The paper's model: {fits['paper']}")
    gains = {k: float(v.restarts[v.selected].heldout_gain) for k, v in usable.items()}
    if len(usable) == 1:
        chosen = next(iter(usable))
        reason = f"the other model refused the fleet: {fits['consensus' if chosen == 'paper' else 'paper']}"
    else:
        low, high = restart_range(usable["paper"])
        spread = float((high - low).max())
        agrees = spread <= MAX_RESTART_SPREAD
        splits = all_or_nothing(usable["paper"].alpha) and not all_or_nothing(usable["consensus"].alpha)
        adequate = gains["paper"] >= ADEQUACY * gains["consensus"] and agrees and not splits
        chosen = "paper" if adequate else "consensus"
        reason = (
            f"the paper's model gains {gains['paper']:.4f} nats/sample on held-out samples, the unconstrained "
            f"classifier {gains['consensus']:.4f}"
            + ("" if agrees else f", and the paper's restarts disagree by up to {spread:.2f}")
            + (", and the paper's model puts every operator at 0 or 1 where the classifier does not" if splits else "")
            + ": "
            + ("one shared suboptimal behaviour explains the fleet" if adequate else "operators fail in their own ways")
        )
    result = usable[chosen]
    result.model_choice = {"chosen": chosen, "heldout_gain": gains, "reason": reason}
    return result


def _em_plan(dataset: FleetDataset, config: Stage1Config, cache_dir: str | Path | None) -> Plan:
    """R restarts of Algorithm 1 (the paper's T, or the components model); finished: the best accepted one."""
    x, _ = dataset.features()
    mu = _priors(dataset, config)
    heldout = _holdout_mask(dataset, config)
    cache = _RestartCache(cache_dir, _fingerprint(dataset, config)) if cache_dir is not None else None
    found = {r: cache.load(r) if cache else None for r in range(config.restarts)}
    todo = [r for r, res in found.items() if res is None]

    def finish(trained: list[RestartResult], train_s: float) -> Stage1Result:
        for result in trained:
            if cache:
                cache.store(result)
            found[result.restart] = result
        results = [found[r] for r in range(config.restarts)]
        accepted = accepted_restarts(results)
        # the best fit among the accepted: on held-out data when there is some, else on the training data
        best = max(accepted, key=lambda res: -res.loss_curve[-1] if np.isnan(res.heldout_gain) else res.heldout_gain)
        model, raw, scores, alt_scores = restart_scores(best, dataset, x, config)
        priors = best.alpha if config.model == "components" else config.alpha_prime
        return Stage1Result(
            dataset.ids,
            best.alpha.copy(),
            model,
            scores,
            results,
            best.restart,
            AlignmentOutcome(AlignmentStatus.NOT_REQUESTED),
            config,
            {"train_s": train_s, "restart_s": [res.seconds for res in results]},
            dataset.dropped,
            config.pool != "sample" and dataset.has_episodes,
            homogeneity_evidence(raw, [d.episodes for d in dataset], priors) if dataset.has_episodes else None,
            sigma=best.sigma.copy(),
            alt_scores=alt_scores,
        )

    jobs = [(r, dataset, x, heldout, mu, config) for r in todo]
    return Plan(config.model, _run_restart, jobs, finish, config.restarts)


def _align(
    result: Stage1Result, dataset: FleetDataset, query: QueryCallback | None, config: Stage1Config, started: float
) -> Stage1Result:
    """Ask the expert (when there is one) and record the verdict and the total time."""
    if query is not None and config.n_queries > 0:
        t_align = time.monotonic()
        queries = result.alignment_queries(dataset, config.n_queries)
        result = result.aligned(decide(queries, query(queries)), dataset)
        result.timing["alignment_s"] = time.monotonic() - t_align
    result.timing["total_s"] = time.monotonic() - started
    return result


def restart_scores(
    result: RestartResult, dataset: FleetDataset, x: np.ndarray, config: Stage1Config
) -> tuple[ScoringModel, list[np.ndarray], list[np.ndarray], list[np.ndarray]]:
    """A restart's f; its per-sample scores per demonstrator; those scores as labelled (pooled as
    configured); and the labelled posteriors of the alternative to optimal (what a flip makes optimal)."""
    model = new_classifier(dataset, x, config)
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


def _run_restart(
    r: int,
    dataset: FleetDataset,
    x: np.ndarray,
    heldout: np.ndarray,
    mu: torch.Tensor,
    config: Stage1Config,
    report: Callable[[tuple[int, int, float, np.ndarray]], None],
) -> RestartResult:
    """One run of Algorithm 1 from a random expertise initialisation, each epoch reported as (r, epoch, loss, alpha)."""
    t0 = time.monotonic()
    seed = config.seed * 1000 + r
    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    z = _labels(dataset)
    x_t, z_t = torch.from_numpy(x[~heldout]), torch.from_numpy(z[~heldout])
    model = new_classifier(dataset, x, config)
    opt = adam(model.parameters(), config.lr)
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
        report((r, epoch, losses[-1], alpha.copy()))
    alpha_t = torch.as_tensor(alpha, dtype=torch.float32, device=config.device)
    sigma_t = torch.as_tensor(sigma, dtype=torch.float32, device=config.device)
    gain, t_stat = _heldout_gain(model, x[heldout], z[heldout], alpha_t, sigma_t, mu, config)
    dispersion = float(np.var(alpha))
    checks = [dispersion_check(alpha, config)]
    if heldout.any():
        checks.append(heldout_check(gain, t_stat, config))
    accepted, reason = acceptance(checks)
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
