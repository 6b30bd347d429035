"""Why the mixture model misses on lapsing fleets: how separable each operator's failures are, and
how much of that the model's shared component can see.

    .venv/bin/python bench/lapse_separability.py --policies bags/policies/Hopper-v5 --seeds 1 3 \
        --out bench/results/issue12/lapses/separability_hopper.json

For every seed a per-operator lapsing fleet (Table 6 general levels, 6 x 5000, mean good run
--lapse-length) is recorded as bench/stage1.py records it, then three things are measured:

1. Separability with the true π*: per operator, its failure kind and the distance
   ||a - π*(s)|| / half-range of its bad steps (median and 10th percentile). π* acts by its mean,
   so its own steps are at distance 0: with π* known, every failure is visible in every step.
2. The shared component's precision: the mixture model's shared network (core/mixture.py: the same
   MLP, Adam learning rate, batch and input normalisation), trained by least squares on the truly
   optimal steps only (90 % of them; the rest held out) for each of --epochs. Its residual is the
   best the shared component can do with perfect labels; failures closer to π* than that blur into π*.
   `--shared-variants` fits it again with a smaller batch, a larger learning rate, a tanh output
   onto the actions' range (π*'s actor squashes its mean so) or wider layers, beside it: whether a
   cheap change narrows that residual. `--precision-only` stops after 1. and 2.
3. Does the objective prefer the truth? `fit_mixture` from its flat start and from the true labels
   (the same EM, only the start changes): α error and held-out log-likelihood of each. When the
   true-labels start drifts away and ends with the higher likelihood, the model's objective itself
   prefers a wrong split of these data, and no search or restart can fix it. Per operator and fit:
   α̂, the alternative's σ (mean over action dimensions, normalised units), the mean posterior of
   its good and of its bad steps, and how far the shared mean μ*(s) lies from π*(s) in the states of
   its good and of its bad steps (median, / half-range). A shared mean far from π* in an operator's
   bad states is the shared network taking that operator's failure there.
   Then each of the two again, cross-fitted from its posteriors (core/mixture.py, `folds`), as the
   cross-fitted rival of a mixture fit is: the shared mean read from the head that judges each
   operator, one its samples never trained.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np
import torch
from recorded_fleet import load_policies
from run_meta import run_meta

from hetero_il_ros.bag_io.fleet import load_fleet, load_ground_truth
from hetero_il_ros.bag_io.record import record_fleet
from hetero_il_ros.core.atomic import atomic_write_text
from hetero_il_ros.core.em import Stage1Config
from hetero_il_ros.core.fleet_sim import LAPSE_LENGTH, operator_kinds, suboptimal_policies, table6_alphas
from hetero_il_ros.core.mixture import BATCH, LR, MIN_LOG_STD, MixturePolicy, fit_mixture
from hetero_il_ros.core.operators import load_calibration
from hetero_il_ros.core.stage1_mixture import CROSS_FIT_FOLDS, heldout_episodes


def optimal_actions(optimal, dataset) -> list[np.ndarray]:
    """π*(s) for every recorded state, per operator: what every distance here is measured from."""
    return [np.stack([optimal.act(s) for s in demo.states]) for demo in dataset]


def separability(pi_star: list[np.ndarray], dataset, labels, kinds: list[str], half) -> list[dict]:
    """Per operator: its failure kind, realised α and how far its bad steps are from π*(s)."""
    rows = []
    for demo, mu, good, kind in zip(dataset, pi_star, labels, kinds, strict=True):
        dist = np.linalg.norm((demo.actions - mu) / half, axis=1)
        bad = dist[~good]
        rows.append(
            {
                "kind": kind,
                "good_distance_median": float(np.median(dist[good])) if good.any() else None,
                "bad_distance_median": float(np.median(bad)) if len(bad) else None,
                "bad_distance_q10": float(np.quantile(bad, 0.1)) if len(bad) else None,
            }
        )
    return rows


def shared_precision(
    dataset,
    labels,
    hidden: tuple[int, ...],
    epochs: list[int],
    seed: int,
    half,
    batch: int = BATCH,
    lr: float = LR,
    squash: bool = False,
) -> list[dict]:
    """The shared network fitted to the truly optimal steps: residual ||a - μ*(s)|| / half-range.

    `batch`, `lr` and `squash` (the output through tanh onto the recorded actions' range, as π*'s own
    actor squashes its mean) are what `--shared-variants` changes: whether a cheap change to the
    training or the output lets the shared component see failures that lie close to π*."""
    states = torch.as_tensor(np.concatenate([d.states for d in dataset]), dtype=torch.float32)
    actions = torch.as_tensor(np.concatenate([d.actions for d in dataset]), dtype=torch.float32)
    good = np.flatnonzero(np.concatenate(labels))
    rng = np.random.default_rng(seed)
    rng.shuffle(good)
    train, test = good[: int(0.9 * len(good))], good[int(0.9 * len(good)) :]
    torch.manual_seed(seed)
    policy = MixturePolicy(states.shape[1], actions.shape[1], 1, hidden)
    policy.set_normalisation(states[train].numpy(), actions[train].numpy())
    opt = torch.optim.Adam(policy.shared.parameters(), lr=lr)
    low, high = actions.min(0).values, actions.max(0).values

    def predict(rows: np.ndarray) -> torch.Tensor:
        if squash:  # the shared network's raw output squashed, on the inputs the mixture gives it
            return (high + low) / 2 + (high - low) / 2 * torch.tanh(policy.shared(policy._normalised(states[rows])))
        return policy.shared_mean(states[rows], torch.zeros(len(rows), dtype=torch.long))

    half_t = torch.as_tensor(half, dtype=torch.float32)
    out, done = [], 0
    for target in sorted(epochs):
        for _ in range(target - done):
            for idx in torch.as_tensor(train)[torch.randperm(len(train))].split(batch):
                loss = (((predict(idx.numpy()) - actions[idx]) / policy.a_scale) ** 2).sum(-1).mean()
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
        done = target
        with torch.no_grad():
            res = {
                name: ((predict(rows) - actions[rows]) / half_t).norm(dim=1).numpy()
                for name, rows in (("train", train), ("heldout", test))
            }
        out.append({"epochs": target, **{f"{k}_median": float(np.median(v)) for k, v in res.items()}})
    return out


SHARED_VARIANTS = {  # --shared-variants: shared_precision's keyword arguments beside the mixture's own
    "batch_128": {"batch": 128},
    "lr_3e-3": {"lr": 3e-3},
    "tanh": {"squash": True},
    "tanh_lr_3e-3": {"squash": True, "lr": 3e-3},
    "wide_512": {"hidden": (512, 512)},
}


def per_operator(fit, pi_star: list[np.ndarray], dataset, labels, kinds: list[str], half: np.ndarray) -> list[dict]:
    """What one fit makes of each operator: α̂, its alternative's σ, the posteriors of its good and bad
    steps, and the shared mean's distance from π* in the states of each."""
    policy, rows = fit.policy, []
    for i, (demo, optimal_mu, good, kind) in enumerate(zip(dataset, pi_star, labels, kinds, strict=True)):
        states = torch.as_tensor(demo.states, dtype=torch.float32)
        with torch.no_grad():  # from the head that judges this operator
            mu = policy.shared_mean(states, torch.full((len(states),), i)).numpy()
        gap = np.linalg.norm((mu - optimal_mu) / half, axis=1)
        post = fit.posteriors[i]
        rows.append(
            {
                "kind": kind,
                "alpha_hat": float(fit.alpha[i]),
                "own_sigma": float(policy.own_log_std[i].detach().clamp_min(MIN_LOG_STD).exp().mean()),
                "posterior_good": float(post[good].mean()) if good.any() else None,
                "posterior_bad": float(post[~good].mean()) if (~good).any() else None,
                "shared_gap_good": float(np.median(gap[good])) if good.any() else None,
                "shared_gap_bad": float(np.median(gap[~good])) if (~good).any() else None,
            }
        )
    return rows


def objective_check(dataset, labels, true_alpha, config: Stage1Config, pi_star, kinds: list[str], half) -> dict:
    """The mixture EM from its flat start and from the true labels, and each cross-fitted from its
    posteriors: α error, held-out log-likelihood and what each makes of every operator."""
    heldout = heldout_episodes(dataset, config)
    result, posteriors = {}, {}
    starts = {"flat": None, "truth": np.concatenate(labels).astype(np.float64)}
    fits = [(name, start, 1) for name, start in starts.items()] + [
        (f"cross-fitted from {n}", n, CROSS_FIT_FOLDS) for n in starts
    ]
    for name, start, folds in fits:
        if isinstance(start, str):  # cross-fitted from that fit's posteriors, as the cross-fitted rival is
            start = np.concatenate(posteriors[start]).astype(np.float64)
        fit = fit_mixture(
            [d.states for d in dataset],
            [d.actions for d in dataset],
            [d.episodes for d in dataset],
            heldout,
            config.epochs,
            config.hidden,
            config.seed,
            start=start,
            precision=config.precision,
            folds=folds,
        )
        posteriors[name] = fit.posteriors
        result[name] = {
            "alpha": fit.alpha.tolist(),
            "mean_abs_error": float(np.abs(fit.alpha - true_alpha).mean()),
            "heldout_loglik": fit.heldout_loglik,
            "persistence": fit.persistence,
            "shared_sigma": float(fit.policy.shared_log_std.detach().clamp_min(MIN_LOG_STD).exp().mean()),
            "operators": per_operator(fit, pi_star, dataset, labels, kinds, half),
        }
        print(
            f"  {name} start: α error {result[name]['mean_abs_error']:.3f}, "
            f"held-out log-likelihood {fit.heldout_loglik:.3f}, shared σ {result[name]['shared_sigma']:.2f}",
            flush=True,
        )
        for op, a in zip(result[name]["operators"], true_alpha, strict=True):
            print(
                f"    {op['kind']:10s} α {a:.2f} -> {op['alpha_hat']:.2f}, own σ {op['own_sigma']:.2f}, "
                f"posterior good/bad {op['posterior_good']:.2f}/{op['posterior_bad']:.2f}, "
                f"|μ* - π*| in good/bad states {op['shared_gap_good']:.2f}/{op['shared_gap_bad']:.2f}",
                flush=True,
            )
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policies", type=Path, required=True)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--samples", type=int, default=5000)
    parser.add_argument("--lapse-length", type=float, default=LAPSE_LENGTH)
    parser.add_argument(
        "--epochs", type=int, nargs="+", default=[50, 200], help="least-squares epochs of the shared network"
    )
    parser.add_argument(
        "--shared-variants", nargs="+", default=[], choices=list(SHARED_VARIANTS), help="also fit these (2.)"
    )
    parser.add_argument("--precision-only", action="store_true", help="measure 1. and 2., not the EM fits of 3.")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    torch.set_num_threads(1)
    optimal, sub = load_policies(args.policies)
    env_id = optimal.metadata["env_id"]
    calibration = load_calibration(args.policies)
    half = (optimal.action_high - optimal.action_low) / 2
    rows = []
    for seed in args.seeds:
        subs = suboptimal_policies("per-operator", optimal, sub, 6, seed, calibration)
        with tempfile.TemporaryDirectory() as tmp:
            fleet = Path(tmp) / "fleet"
            record_fleet(
                env_id,
                optimal,
                subs,
                table6_alphas(6, "general"),
                args.samples,
                fleet,
                seed=seed,
                mode="lapses",
                lapse_length=args.lapse_length,
            )
            dataset, recordings, _ = load_fleet(fleet)
            truth = load_ground_truth(fleet, recordings)
        labels, true_alpha = truth.aligned(dataset), truth.realised_alphas(dataset)
        config = Stage1Config(model="mixture", seed=seed)
        print(f"{env_id} seed {seed}", flush=True)
        kinds = operator_kinds(6, seed, calibration)
        pi_star = optimal_actions(optimal, dataset)
        operators = separability(pi_star, dataset, labels, kinds, half)
        for op, a in zip(operators, true_alpha, strict=True):
            print(
                f"  {op['kind']:10s} α {a:.3f}: bad steps at {op['bad_distance_median']:.3f} "
                f"(10 %: {op['bad_distance_q10']:.3f}) from π*"
            )
        precision = shared_precision(dataset, labels, config.hidden, args.epochs, seed, half)
        variants = {}
        for name in args.shared_variants:
            kwargs = {"hidden": config.hidden, **SHARED_VARIANTS[name]}
            variants[name] = shared_precision(dataset, labels, epochs=args.epochs, seed=seed, half=half, **kwargs)
        for name, entries in [("the mixture's", precision), *variants.items()]:
            for p in entries:
                print(
                    f"  shared network ({name}) on the optimal steps, {p['epochs']} epochs: "
                    f"residual {p['train_median']:.3f} (held out {p['heldout_median']:.3f})",
                    flush=True,
                )
        row = {
            "env": env_id,
            "seed": seed,
            "alpha_true": true_alpha.tolist(),
            "operators": operators,
            "shared_precision": precision,
            "shared_variants": variants,
        }
        if not args.precision_only:
            row["objective"] = objective_check(dataset, labels, true_alpha, config, pi_star, kinds, half)
        rows.append(row)
    atomic_write_text(args.out, json.dumps({"meta": run_meta(), "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
