"""Stage 1 with the consensus model (core/consensus.py): an honest classifier of who recorded each
sample, then the shares W of the behaviour every operator has in common.

The classifier is cross-fitted: the fleet is cut into CONSENSUS_FOLDS folds — by episode when the
recordings have episodes, since samples of one episode resemble each other and a classifier that
saw an episode recognises it rather than the behaviour — and each fold is scored by a copy trained
on the others (the copies train side by side in worker processes). Its out-of-fold log-likelihood
gain over the priors is the held-out test: a fleet whose operators cannot be told apart is refused,
as in the paper's model. f, for Stage 2 and for new samples, is the copy with the best held-out
likelihood, with W and the temperature folded into its head.

The paper's dispersion criterion is not applied here. It guards EM against its degenerate fixed
point, where every α̂ collapses onto one value; the weights W have no such fixed point, and close
α̂ are an estimate like any other (the trust verdict says when their intervals overlap). Applied
anyway it refused right fits of operators 0.02 apart (Var(α̂) 3e-4 against ε = 5e-4, error 0.02),
and `auto` then fell back to the paper's model, which was wrong there by 0.46.

Where the fleet's own evidence says skill is constant per episode (pooling.homogeneity_evidence,
from the averaged fit, above -LAPSE_EVIDENCE), an episode's posteriors pool by their summed
evidence (pooling.EVIDENCE), not averaged: α is the mean of the pooled posteriors, and single
posteriors fall short of 1 on π*'s samples (λ_W is a minimum over noisy ratios: 0.69-0.72 on
average), so an averaged π* episode scored 0.6-0.9 and every α̂ fell short in proportion to α.
Summed, a long episode is called π*'s or not, and the short ones stay uncertain. Where skill
switches inside episodes, summing calls the mixed episodes for their failures and drove a lapsing
fleet's α̂ to 0, so they stay averaged (and auto fits the mixture there). Measured on per-operator
fleets, pairs drawn, 5 seeds each (bench/stage1.py): mean abs α error at general levels Hopper
0.042 -> 0.012, HalfCheetah 0.044 -> 0.024, Walker2d 0.055 -> 0.037, Swimmer 0.032 -> 0.008; at
low levels about the same (0.011-0.023), where calling whole episodes makes close operators tie
more often (Spearman Hopper 0.91 -> 0.82, Walker2d 0.44 -> 0.78).
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
import torch
from torch.nn.functional import cross_entropy

from hetero_il_ros.core import stage1_base as base
from hetero_il_ros.core.alignment import AlignmentOutcome, AlignmentStatus
from hetero_il_ros.core.consensus import calibrate_temperature, fit_weights, posteriors
from hetero_il_ros.core.dataset import FleetDataset
from hetero_il_ros.core.optimiser import adam
from hetero_il_ros.core.pooling import homogeneity_evidence, pool_fleet
from hetero_il_ros.core.stage1_config import CONSENSUS_FOLDS, LAPSE_EVIDENCE, Stage1Config

STARTS_PER_RESTART = 4  # random starts of the W search per configured restart: the search is cheap


def consensus_plan(dataset: FleetDataset, config: Stage1Config) -> base.Plan:
    """The consensus model as jobs (one classifier copy per fold) and its finish; see the module docstring."""
    x, z = dataset.features()
    fold_of = _folds(dataset, config)
    jobs = [(k, dataset, x, z, fold_of, config) for k in range(CONSENSUS_FOLDS)]

    def finish(folds: list[dict], train_s: float) -> base.Stage1Result:
        return _finish(dataset, config, x, z, fold_of, folds, train_s)

    return base.Plan("consensus", _train_fold, jobs, finish, CONSENSUS_FOLDS)


def _finish(
    dataset: FleetDataset,
    config: Stage1Config,
    x: np.ndarray,
    z: np.ndarray,
    fold_of: np.ndarray,
    folds: list[dict],
    train_s: float,
) -> base.Stage1Result:
    """The calibrated out-of-fold classifier, the shares W fitted to it, and f from the best fold's copy."""
    logits = np.empty((len(x), len(dataset)), np.float64)
    for k, fold in enumerate(folds):
        logits[fold_of == k] = fold["logits"]
    temperature = calibrate_temperature(logits, z)
    q = torch.softmax(torch.as_tensor(logits / temperature), dim=-1).numpy()
    mu = dataset.sizes / dataset.num_samples
    gains = np.log(np.clip(q[np.arange(len(z)), z], 1e-12, None)) - np.log(mu[z])
    gain = float(gains.mean())
    t_stat = float(gain / (gains.std(ddof=1) / np.sqrt(len(gains)) + 1e-12))

    def pool(r: np.ndarray) -> np.ndarray:
        return np.concatenate(pool_fleet(dataset.split(r), dataset, config.pool))

    fit = fit_weights(
        q, z, dataset.sizes, pool, config.restarts * STARTS_PER_RESTART, np.random.default_rng(config.seed)
    )
    weights = np.array(fit.starts[fit.best]["weights"])
    raw = dataset.split(posteriors(q, z, weights).astype(np.float32))
    alpha = fit.alpha.copy()
    homogeneity = homogeneity_evidence(raw, [d.episodes for d in dataset], alpha) if dataset.has_episodes else None
    summed = homogeneity is not None and homogeneity > -LAPSE_EVIDENCE
    scores = pool_fleet(raw, dataset, config.pool, evidence="sum" if summed else "mean")
    if summed:
        alpha = np.array([float(s.mean()) for s in scores])
    best_fold = int(np.argmin([f["heldout_nll"] for f in folds]))
    restarts = []
    for i, run in enumerate(fit.starts):
        start_alpha = alpha if i == fit.best else np.array(run["alpha"])
        checks = [base.heldout_check(gain, t_stat, config)]
        accepted, reason = base.acceptance(checks)
        restarts.append(
            base.RestartResult(
                i,
                config.seed,
                np.array(run["init"]),
                start_alpha,
                folds[best_fold]["loss_curve"],
                [run["init"], run["weights"]],
                float(np.var(start_alpha)),
                accepted,
                reason,
                train_s / len(fit.starts),
                gain,
                t_stat,
                folds[best_fold]["state_dict"],
            )
        )
    if not restarts[fit.best].accepted:
        base.accepted_restarts([restarts[fit.best]])  # raises NotIdentifiableError with the reasons
    selected = fit.best
    model = base.new_classifier(dataset, x, config)
    model.load_state_dict({**folds[best_fold]["state_dict"], **_head(model, weights, temperature)})
    model.eval()
    result = base.Stage1Result(
        dataset.ids,
        alpha,
        model,
        scores,
        restarts,
        selected,
        AlignmentOutcome(AlignmentStatus.NOT_REQUESTED),
        config,
        {"train_s": train_s, "restart_s": [f["seconds"] for f in folds]},
        dataset.dropped,
        config.pool != "sample" and dataset.has_episodes,
        homogeneity,
    )
    return result


def _head(model, weights: np.ndarray, temperature: float) -> dict[str, torch.Tensor]:
    return {
        "shared_weights": torch.as_tensor(weights, dtype=model.shared_weights.dtype),
        "temperature": torch.tensor([temperature], dtype=model.temperature.dtype),
    }


def _folds(dataset: FleetDataset, config) -> np.ndarray:
    """Each sample's fold: whole episodes per fold when episodes are recorded, else single samples."""
    rng = np.random.default_rng(config.seed + 104_729)
    out = []
    for d in dataset:
        group, n_groups = base.episode_groups(d, CONSENSUS_FOLDS)
        fold_of_group = np.empty(n_groups, np.int64)
        fold_of_group[rng.permutation(n_groups)] = np.arange(n_groups) % CONSENSUS_FOLDS
        out.append(fold_of_group[group])
    return np.concatenate(out)


def _train_fold(
    k: int,
    dataset: FleetDataset,
    x: np.ndarray,
    z: np.ndarray,
    fold_of: np.ndarray,
    config,
    report: Callable[[tuple[int, int, float]], None],
) -> dict:
    """One copy of the classifier, trained without fold k; its logits and NLL on fold k."""
    t0 = time.monotonic()
    seed = config.seed * 1000 + k
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    train, test = fold_of != k, fold_of == k
    xt, zt = torch.from_numpy(x[train]), torch.from_numpy(z[train])
    model = base.new_classifier(dataset, x, config)
    opt = adam(model.parameters(), config.lr)
    losses = []
    for epoch in range(1, config.epochs + 1):
        loss = base.train_epoch(model, opt, xt, zt, config, gen, lambda xb, zb: cross_entropy(model.raw(xb), zb))
        losses.append(loss)
        report((k, epoch, losses[-1]))
    model.eval()
    with torch.no_grad():
        logits = model.raw(torch.from_numpy(x[test]).to(config.device)).double().cpu()
        nll = float(torch.nn.functional.cross_entropy(logits, torch.from_numpy(z[test])))
    state = {
        n: v.detach().cpu().clone() for n, v in model.state_dict().items() if n not in ("shared_weights", "temperature")
    }
    return {
        "logits": logits.numpy(),
        "heldout_nll": nll,
        "loss_curve": losses,
        "state_dict": state,
        "seconds": time.monotonic() - t0,
    }
