"""Stage 1 with the mixture model (core/mixture.py): the shared π* and each operator's own alternative,
fitted to how the operators act in the same state, skill smoothed along each episode by a Markov chain.

Two fits: one from the flat start, one from the first's posteriors with every alternative refitted to
its operator's whole behaviour; and, where another model's posteriors are given (auto passes the
consensus fit's), a third fit from those, in a worker beside the first two. Where an operator's
failure acts much like π* (a small bias, a short lag), the model can explain its steps either way and
the fits part; their spread on each operator is what the trust verdict reads as the fit's doubt
(core/trust.py), so such an α̂ is flagged rather than stated. The fit with the higher held-out
likelihood is kept. Where an expert will answer, the same EM cross-fitted from the kept fit's
posteriors is its rival where the two part (`cross_fit_plan`, core/rival.py): the expert's answers on
samples the two label differently weigh them per operator.

Why the third start: which split the EM reaches from the flat start is largely chance (on lapsing
HalfCheetah fleets the same fleet gave 0.37 or 0.015 mean abs α error with another seed), while the
consensus fit's posteriors, wrong as they are where skill lapses (0.17-0.45), lie in the right
basin more often. Measured (bench/stage1.py, lapses, L = 20, 4 tasks x 5 seeds, `auto`): mean abs α
error 0.091 against 0.170 with the flat fits alone, HalfCheetah 0.165 -> 0.060, Swimmer 0.222 ->
0.085, Walker2d 0.132 -> 0.097, Hopper 0.160 -> 0.122. bench/lapse_separability.py shows why
Hopper gains least: started at the true labels, the fit keeps them and has the higher held-out
likelihood on HalfCheetah and Swimmer (a search problem, which a better start solves), but drifts to
a likelier wrong split on Hopper, whose noise and bias failures lie as close to π* as the shared
network's own error.

The scores are the smoothed posteriors (each sample's P(π*) given its operator and its episode). f, for
Stage 2 and for new samples, is the paper's one-logit classifier trained on those posteriors as soft
labels: it scores a single (s, a) without knowing the operator, as every user of f expects. The
held-out test asks whether the shared component explains held-out episodes better than each operator's
own alternative alone; a fleet where it does not (nobody shares a behaviour) is refused. As for the
consensus model, the paper's dispersion criterion does not apply (close α̂ are an estimate, not a
collapse) and an alignment answer cannot flip the result: π* is what the operators share.
`pool = sample` turns the smoothing off; `episode` and `markov` both smooth along the chain, whose
persistence grid reaches whole-episode skill.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import replace

import numpy as np
import torch
from torch.nn.functional import binary_cross_entropy_with_logits

from hetero_il_ros.core import stage1_base as base
from hetero_il_ros.core.alignment import RIVAL_MIN_GAP, AlignmentOutcome, AlignmentStatus
from hetero_il_ros.core.dataset import FleetDataset
from hetero_il_ros.core.mixture import fit_mixture
from hetero_il_ros.core.optimiser import adam
from hetero_il_ros.core.scoring_model import ScoringModel
from hetero_il_ros.core.stage1_config import MIN_SHARED_ALPHA, MIXTURE_FITS, Stage1Config

# what the per-operator record, the report and the messages call the kept fit and its cross-fitted rival
FIT_NAMES = ("mixture", "cross-fitted mixture")
CROSS_FIT_FOLDS = 2  # shared heads of the cross-fitted rival (`cross_fit_plan`)


def mixture_plan(dataset: FleetDataset, config: Stage1Config, start: list[np.ndarray] | None = None) -> base.Plan:
    """The flat start and its refit as one job; given `start` (another model's P(π*) of every sample, per
    operator), a fit from it as a second job beside the first. The fit with the higher held-out
    likelihood is kept (`_finish`)."""
    jobs = [(dataset, config, None)] + ([] if start is None else [(dataset, config, np.concatenate(start))])

    def finish(outputs: list[dict], train_s: float) -> base.Stage1Result:
        return _finish(dataset, config, outputs, train_s)

    job_fits = (MIXTURE_FITS, 1)[: len(jobs)]
    return base.Plan("mixture", _fit_job, jobs, finish, sum(job_fits), job_fits=job_fits)


def _fit_job(
    dataset: FleetDataset, config: Stage1Config, start: np.ndarray | None, report: Callable[[tuple], None]
) -> dict:
    """Without `start`: the mixture EM from the flat start and again from its posteriors (units 0 and 1);
    with it: one fit from `start` (unit MIXTURE_FITS). `config.epochs` M-step epochs each; then f trained
    on the posteriors of the job's fit with the higher held-out likelihood."""
    heldout = heldout_episodes(dataset, config)
    episodes = _episodes(dataset, config)
    units = range(MIXTURE_FITS) if start is None else [MIXTURE_FITS]
    fits = []
    sizes = np.cumsum([len(d) for d in dataset])[:-1]
    for unit in units:
        t0 = time.monotonic()
        alpha_init = (
            np.full(len(dataset), 0.5) if start is None else np.array([p.mean() for p in np.split(start, sizes)])
        )
        fit = fit_mixture(
            [d.states for d in dataset],
            [d.actions for d in dataset],
            episodes,
            heldout,
            config.epochs,
            config.hidden,
            config.seed + unit,
            lambda epoch, loss, alpha, unit=unit: report((unit, epoch, loss, alpha)),
            start,
            config.precision,
        )
        start = np.concatenate(fit.posteriors)
        fits.append((fit, time.monotonic() - t0, alpha_init))
    checks = [_checks(fit.alpha, fit.heldout_gain, fit.heldout_t, config) for fit, _, _ in fits]
    best = max(range(len(fits)), key=lambda u: _rank(checks[u][0], fits[u][0].heldout_loglik))
    model = soft_label_f(dataset, config, fits[best][0].posteriors)
    return {
        "units": list(units),
        "fits": [_summary(*fit, check) for fit, check in zip(fits, checks, strict=True)],
        "best": best,
        "state_dict": {n: v.detach().cpu().clone() for n, v in model.state_dict().items()},
    }


def _episodes(dataset: FleetDataset, config: Stage1Config) -> list[np.ndarray] | None:
    """Each operator's episode ids for the skill chain; None where none were recorded or pooling is off."""
    return [d.episodes for d in dataset] if dataset.has_episodes and config.pool != "sample" else None


def soft_label_f(dataset: FleetDataset, config: Stage1Config, targets: list[np.ndarray]) -> ScoringModel:
    """The paper's one-logit f trained, `config.epochs` epochs, on each sample's P(π*) (`targets`, per
    operator) as a soft label: a scorer of a single (s, a) that knows nothing of who recorded it."""
    x, _ = dataset.features()
    model = base.new_classifier(dataset, x, replace(config, model="mixture"))
    opt = adam(model.parameters(), config.lr)
    gen = torch.Generator().manual_seed(config.seed)
    labels = torch.as_tensor(np.concatenate(targets), dtype=torch.float32)
    for _ in range(config.epochs):
        base.train_epoch(
            model,
            opt,
            torch.from_numpy(x),
            labels,
            config,
            gen,
            lambda xb, tb: binary_cross_entropy_with_logits(model.logit(xb), tb),
        )
    model.eval()
    return model


def _rank(accepted: bool, heldout_loglik: float) -> tuple[bool, float]:
    """How fits compare: one that passes the checks first, then the higher held-out log-likelihood."""
    return accepted, heldout_loglik


def _summary(fit, seconds: float, alpha_init: np.ndarray, check: tuple[bool, str]) -> dict:
    """What the result keeps of one fit and its verdict (not its networks: f is what is saved and scores
    new samples)."""
    return {
        "accepted": check[0],
        "reason": check[1],
        "alpha_init": alpha_init,
        "alpha": fit.alpha,
        "posteriors": fit.posteriors,
        "persistence": fit.persistence,
        "heldout_gain": fit.heldout_gain,
        "heldout_t": fit.heldout_t,
        "heldout_loglik": fit.heldout_loglik,
        "loss_curve": fit.loss_curve,
        "alpha_trajectory": fit.alpha_trajectory,
        "seconds": seconds,
    }


def _finish(dataset: FleetDataset, config: Stage1Config, outputs: list[dict], train_s: float) -> base.Stage1Result:
    """Every fit of every job as a restart (the trust verdict reads their disagreement); the best one selected."""
    restarts = []
    for out in outputs:
        for k, (unit, fit) in enumerate(zip(out["units"], out["fits"], strict=True)):
            restarts.append(
                base.RestartResult(
                    unit,
                    config.seed + unit,
                    fit["alpha_init"],
                    fit["alpha"],
                    fit["loss_curve"],
                    fit["alpha_trajectory"],
                    float(np.var(fit["alpha"])),
                    fit["accepted"],
                    fit["reason"] + f"; held-out log-likelihood {fit['heldout_loglik']:.3f}",
                    fit["seconds"],
                    fit["heldout_gain"],
                    fit["heldout_t"],
                    out["state_dict"] if k == out["best"] else {},
                )
            )
    fits = [fit for out in outputs for fit in out["fits"]]
    trained = [i for i, restart in enumerate(restarts) if restart.state_dict]  # each job's best, which has an f
    selected = max(trained, key=lambda i: _rank(fits[i]["accepted"], fits[i]["heldout_loglik"]))
    base.accepted_restarts([restarts[selected]])  # raises NotIdentifiableError with the reasons when refused
    chosen = fits[selected]
    model = base.new_classifier(dataset, None, config)  # its normalisation comes with the weights
    model.load_state_dict(restarts[selected].state_dict)
    model.eval()
    result = base.Stage1Result(
        dataset.ids,
        np.asarray(chosen["alpha"], np.float64),
        model,
        list(chosen["posteriors"]),
        restarts,
        selected,
        AlignmentOutcome(AlignmentStatus.NOT_REQUESTED),
        config,
        {"train_s": train_s, "restart_s": [f["seconds"] for f in fits], "persistence": chosen["persistence"]},
        dataset.dropped,
        chosen["persistence"] > 0,
        None,  # the chain chooses its persistence: there is no pooling choice for the evidence to contradict
    )
    return result


def cross_fit_plan(dataset: FleetDataset, config: Stage1Config, kept: base.Stage1Result) -> base.Plan:
    """One job: the mixture EM again from the kept fit's posteriors with its shared component
    cross-fitted (`CROSS_FIT_FOLDS` heads, each operator judged by a head its samples never trained);
    its finish hands back `kept` with that fit as its rival where the two part (`_cross_fit_rival`)."""

    def finish(outputs: list[dict], train_s: float) -> base.Stage1Result:
        kept.rival = _cross_fit_rival(kept.alpha, outputs[0], config)
        kept.timing["train_s"] = train_s
        return kept

    return base.Plan(FIT_NAMES[1], _cross_fit_job, [(dataset, config, np.concatenate(kept.scores))], finish, 1)


def _cross_fit_job(
    dataset: FleetDataset, config: Stage1Config, start: np.ndarray, report: Callable[[tuple], None]
) -> dict:
    """The cross-fitted EM of `cross_fit_plan`: its α̂, posteriors and held-out checks' inputs."""
    fit = fit_mixture(
        [d.states for d in dataset],
        [d.actions for d in dataset],
        _episodes(dataset, config),
        heldout_episodes(dataset, config),
        config.epochs,
        config.hidden,
        config.seed + MIXTURE_FITS + 1,
        lambda epoch, loss, alpha: report((0, epoch, loss, alpha)),
        start,
        config.precision,
        folds=CROSS_FIT_FOLDS,
    )
    return {"alpha": fit.alpha, "posteriors": fit.posteriors, "gain": fit.heldout_gain, "t": fit.heldout_t}


def _cross_fit_rival(kept_alpha: np.ndarray, cross: dict, config: Stage1Config) -> base.Rival | None:
    """The cross-fitted fit as the kept fit's rival, where it passed its checks and puts some
    operator's α̂ more than RIVAL_MIN_GAP from the kept fit's.

    Why: the held-out likelihood can prefer a split that is wrong on one operator, most often one whose
    failure is a constant bias. The shared network then takes the biased actions in the states that
    operator's lapses led it into, where no other operator's steps hold it to π*, and that operator's
    own alternative goes broad. On lapsing HalfCheetah seed 0 the fit started at the true labels
    drifted there (the bias operator from 0.59 to 0.94, held-out log-likelihood 4.52 against the flat
    fit's 3.72, which was right; bench/lapse_separability.py). Judged by a head that never saw its
    samples, the bias operator's steps in those states are measured against π* as the other operators
    show it: the same EM cross-fitted from the drifted fit's posteriors put it back at 0.59 (mean abs
    α error 0.066 -> 0.017). The cross-fitted head is worse where an operator's good steps lie in
    states nobody else visits, so it is a rival for the expert's answers to weigh against it operator
    by operator, not the fit: from the same Walker2d start it took the bias operator back to 0.60 and the
    random one (truth 0.48) from 0.39 to 0.20.
    Measured (bench/stage1.py, lapses, 20 fleets, the ground truth answering): mean abs α error 0.078
    against 0.081 with the flat-start fit as the rival and 0.085 with none, better than the flat-start
    rival on 8 fleets and worse on 5; Stage 1 precision 0.886 against 0.869 (bench/results/issue12/cross_fit/)."""
    accepted, _ = _checks(cross["alpha"], cross["gain"], cross["t"], config)
    alpha = np.asarray(cross["alpha"], np.float64)
    if not accepted or np.abs(alpha - kept_alpha).max() <= RIVAL_MIN_GAP:
        return None
    return base.Rival(FIT_NAMES, alpha, list(cross["posteriors"]))


def _checks(alpha: np.ndarray, gain: float, t_stat: float, config: Stage1Config) -> tuple[bool, str]:
    """The held-out test, and that the shared behaviour is shared: used by one operator alone, it is that
    operator's own behaviour as much as π* (a fleet with no optimal steps at all ends there)."""
    users = int((np.asarray(alpha) >= MIN_SHARED_ALPHA).sum())
    shared = (users >= 2, f"{users} operators share the behaviour called optimal (α̂ >= {MIN_SHARED_ALPHA:g}), need 2")
    return base.acceptance([base.heldout_check(gain, t_stat, config), shared])


def heldout_episodes(dataset: FleetDataset, config: Stage1Config) -> np.ndarray:
    """All rows, in operator order: True for a seeded `config.holdout` of each operator's episodes (of its
    samples when it recorded fewer than 1 / holdout episodes): held-out samples of an episode the model
    trained on would be recognised, not predicted."""
    rng = np.random.default_rng(config.seed + 7919)
    masks = []
    for d in dataset:
        group, n_groups = base.episode_groups(d, math.ceil(1 / config.holdout) if config.holdout > 0 else 1)
        k = min(n_groups - 1, round(config.holdout * n_groups))
        held = np.zeros(n_groups, bool)
        held[rng.choice(n_groups, size=k, replace=False)] = True
        masks.append(held[group])
    return np.concatenate(masks)
