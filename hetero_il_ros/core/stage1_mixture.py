"""Stage 1 with the mixture model (core/mixture.py): the shared π* and each operator's own alternative,
fitted to how the operators act in the same state, skill smoothed along each episode by a Markov chain.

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

import time
from collections.abc import Callable

import numpy as np
import torch
from torch.nn.functional import binary_cross_entropy_with_logits

from hetero_il_ros.core import stage1_base as base
from hetero_il_ros.core.alignment import AlignmentOutcome, AlignmentStatus
from hetero_il_ros.core.dataset import FleetDataset
from hetero_il_ros.core.mixture import fit_mixture
from hetero_il_ros.core.stage1_config import Stage1Config


def mixture_plan(dataset: FleetDataset, config: Stage1Config) -> base.Plan:
    """One job (the EM and f's training), and its finish."""

    def finish(outputs: list[dict], train_s: float) -> base.Stage1Result:
        return _finish(dataset, config, outputs[0], train_s)

    return base.Plan("mixture", _fit_job, [(dataset, config)], finish, 1)


def _fit_job(dataset: FleetDataset, config: Stage1Config, report: Callable[[tuple], None]) -> dict:
    """The mixture EM (`config.epochs` M-step epochs), then f trained on its posteriors for as many."""
    t0 = time.monotonic()
    heldout = heldout_episodes(dataset, config)
    fit = fit_mixture(
        [d.states for d in dataset],
        [d.actions for d in dataset],
        [d.episodes for d in dataset] if dataset.has_episodes and config.pool != "sample" else None,
        heldout,
        config.epochs,
        config.hidden,
        config.seed,
        lambda epoch, loss, alpha: report((0, epoch, loss, alpha)),
    )
    x, _ = dataset.features()
    model = base.new_classifier(dataset, x, config)
    opt = torch.optim.Adam(model.parameters(), lr=config.lr)
    gen = torch.Generator().manual_seed(config.seed)
    targets = torch.as_tensor(np.concatenate(fit.posteriors), dtype=torch.float32)
    for _ in range(config.epochs):
        base.train_epoch(
            model,
            opt,
            torch.from_numpy(x),
            targets,
            config,
            gen,
            lambda xb, tb: binary_cross_entropy_with_logits(model.logit(xb), tb),
        )
    return {
        "alpha": fit.alpha,
        "posteriors": fit.posteriors,
        "raw_posteriors": fit.raw_posteriors,
        "persistence": fit.persistence,
        "heldout_gain": fit.heldout_gain,
        "heldout_t": fit.heldout_t,
        "loss_curve": fit.loss_curve,
        "alpha_trajectory": fit.alpha_trajectory,
        "state_dict": {n: v.detach().cpu().clone() for n, v in model.state_dict().items()},
        "seconds": time.monotonic() - t0,
    }


def _finish(dataset: FleetDataset, config: Stage1Config, out: dict, train_s: float) -> base.Stage1Result:
    checks = [base.heldout_check(out["heldout_gain"], out["heldout_t"], config)]
    accepted, reason = base.acceptance(checks)
    restart = base.RestartResult(
        0,
        config.seed,
        np.full(len(dataset), 0.5),
        out["alpha"],
        out["loss_curve"],
        out["alpha_trajectory"],
        float(np.var(out["alpha"])),
        accepted,
        reason,
        out["seconds"],
        out["heldout_gain"],
        out["heldout_t"],
        out["state_dict"],
    )
    base.accepted_restarts([restart])  # raises NotIdentifiableError with the reasons when refused
    x, _ = dataset.features()
    model = base.new_classifier(dataset, x, config)
    model.load_state_dict(out["state_dict"])
    model.eval()
    smoothed = out["persistence"] > 0
    return base.Stage1Result(
        dataset.ids,
        np.asarray(out["alpha"], np.float64),
        model,
        list(out["posteriors"]),
        [restart],
        0,
        AlignmentOutcome(AlignmentStatus.NOT_REQUESTED),
        config,
        {"train_s": train_s, "restart_s": [out["seconds"]], "persistence": out["persistence"]},
        dataset.dropped,
        smoothed,
        None,  # the chain chooses its persistence: there is no pooling choice for the evidence to contradict
    )


def heldout_episodes(dataset: FleetDataset, config: Stage1Config) -> np.ndarray:
    """All rows, in operator order: True for a seeded `config.holdout` of each operator's episodes (of its
    samples when it recorded fewer than 1 / holdout episodes): held-out samples of an episode the model
    trained on would be recognised, not predicted."""
    rng = np.random.default_rng(config.seed + 7919)
    masks = []
    for d in dataset:
        groups = np.asarray(d.episodes) if d.episodes is not None else np.arange(len(d))
        _, group = np.unique(groups, return_inverse=True)
        n_groups = int(group.max()) + 1
        if config.holdout > 0 and n_groups * config.holdout < 1:
            group, n_groups = np.arange(len(d)), len(d)
        k = min(n_groups - 1, round(config.holdout * n_groups))
        held = np.zeros(n_groups, bool)
        held[rng.choice(n_groups, size=k, replace=False)] = True
        masks.append(held[group])
    return np.concatenate(masks)
