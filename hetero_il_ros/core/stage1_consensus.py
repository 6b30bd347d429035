"""Stage 1 with the consensus model (core/consensus.py): an honest classifier of who recorded each
sample, then the shares W of the behaviour every operator has in common.

The classifier is cross-fitted: the fleet is cut into CONSENSUS_FOLDS folds — by episode when the
recordings have episodes, since samples of one episode resemble each other and a classifier that
saw an episode recognises it rather than the behaviour — and each fold is scored by a copy trained
on the others (the copies train side by side in worker processes). Its out-of-fold log-likelihood
gain over the priors is the held-out test: a fleet whose operators cannot be told apart is refused,
as in the paper's model. f, for Stage 2 and for new samples, is the copy with the best held-out
likelihood, with W and the temperature folded into its head.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
import torch

from hetero_il_ros.core.alignment import AlignmentOutcome, AlignmentStatus
from hetero_il_ros.core.consensus import calibrate_temperature, fit_weights, posteriors
from hetero_il_ros.core.dataset import FleetDataset
from hetero_il_ros.core.pooling import homogeneity_evidence, pool_fleet
from hetero_il_ros.core.stage1_config import CONSENSUS_FOLDS
from hetero_il_ros.core.workers import default_workers, run_jobs

STARTS_PER_RESTART = 4  # random starts of the W search per configured restart: the search is cheap


def fit_consensus(dataset: FleetDataset, config, progress: Callable | None, started: float):
    """A Stage1Result (alignment not yet asked) of the consensus model; see the module docstring."""
    from hetero_il_ros.core.em import (
        RestartResult,
        Stage1Progress,
        Stage1Result,
        _new_model,
        accepted_restarts,
    )

    x, z = dataset.features()
    fold_of = _folds(dataset, config)
    epochs_done = [0]
    total = CONSENSUS_FOLDS * config.epochs

    def on_epoch(event: tuple[int, int, float]) -> None:
        k, epoch, loss = event
        epochs_done[0] += 1
        if progress is not None:
            eta = (time.monotonic() - started) / epochs_done[0] * (total - epochs_done[0])
            alpha = np.full(len(dataset), np.nan)
            progress(Stage1Progress(k, CONSENSUS_FOLDS, epoch, config.epochs, loss, alpha, float("nan"), eta))

    workers = config.workers or default_workers(CONSENSUS_FOLDS)
    jobs = [(k, dataset, x, z, fold_of, config) for k in range(CONSENSUS_FOLDS)]
    folds = run_jobs(_train_fold, jobs, workers, on_epoch)
    train_s = time.monotonic() - started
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
    best_fold = int(np.argmin([f["heldout_nll"] for f in folds]))
    restarts = []
    for i, run in enumerate(fit.starts):
        alpha = fit.alpha if i == fit.best else np.array(run["alpha"])
        dispersion = float(np.var(alpha))
        checks = [
            (dispersion > config.dispersion_eps, f"Var(alpha) = {dispersion:.3g} vs eps = {config.dispersion_eps:g}"),
            (
                t_stat > config.min_heldout_t,
                f"held-out gain {gain:.2e} nats/sample, t = {t_stat:.1f} vs {config.min_heldout_t:g}",
            ),
        ]
        restarts.append(
            RestartResult(
                i,
                config.seed,
                np.array(run["init"]),
                alpha,
                folds[best_fold]["loss_curve"],
                [run["init"], run["weights"]],
                dispersion,
                all(ok for ok, _ in checks),
                "; ".join(("ok: " if ok else "FAILED: ") + text for ok, text in checks),
                train_s / len(fit.starts),
                gain,
                t_stat,
                folds[best_fold]["state_dict"],
            )
        )
    if not restarts[fit.best].accepted:
        accepted_restarts([restarts[fit.best]])  # raises NotIdentifiableError with the reasons
    selected = fit.best
    alpha = fit.alpha.copy()
    weights = np.array(fit.starts[selected]["weights"])
    model = _new_model(dataset, x, config)
    model.load_state_dict({**folds[best_fold]["state_dict"], **_head(model, weights, temperature)})
    model.eval()
    raw = dataset.split(posteriors(q, z, weights).astype(np.float32))
    result = Stage1Result(
        dataset.ids,
        alpha,
        model,
        pool_fleet(raw, dataset, config.pool),
        restarts,
        selected,
        AlignmentOutcome(AlignmentStatus.NOT_REQUESTED),
        config,
        {"train_s": train_s, "restart_s": [f["seconds"] for f in folds]},
        dataset.dropped,
        config.pool != "sample" and dataset.has_episodes,
        homogeneity_evidence(raw, [d.episodes for d in dataset], alpha) if dataset.has_episodes else None,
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
        groups = np.asarray(d.episodes) if d.episodes is not None else np.arange(len(d))
        _, group = np.unique(groups, return_inverse=True)
        n_groups = int(group.max()) + 1
        if n_groups < CONSENSUS_FOLDS:  # too few episodes to keep them whole: cut by sample
            group, n_groups = np.arange(len(d)), len(d)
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
    from hetero_il_ros.core.em import _new_model

    t0 = time.monotonic()
    seed = config.seed * 1000 + k
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    train, test = fold_of != k, fold_of == k
    xt, zt = torch.from_numpy(x[train]), torch.from_numpy(z[train])
    model = _new_model(dataset, x, config)
    opt = torch.optim.Adam(model.parameters(), lr=config.lr)
    losses = []
    for epoch in range(1, config.epochs + 1):
        model.train()
        perm = torch.randperm(len(xt), generator=gen)
        total = 0.0
        for start in range(0, len(perm), config.batch_size):
            idx = perm[start : start + config.batch_size]
            loss = torch.nn.functional.cross_entropy(model.raw(xt[idx].to(config.device)), zt[idx].to(config.device))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total += loss.item() * len(idx)
        losses.append(total / len(perm))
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
