"""Is a failed Stage 1 fit a search failure or an objective that prefers the wrong split?

    .venv/bin/python bench/stage1_oracle_init.py --policies bags/policies/Walker2d-v5 --test low --seeds 0 1 2

Records a Table 6 fleet (6 x 5000) and runs Stage 1's restarts (its defaults, or those changed by
--set) plus one more restart of the same Algorithm 1 started at the true expertise instead of at
random (the only change).
Per seed it prints, for every random restart and for the oracle-started one: α̂, the held-out
gain that ranks restarts (nats/sample over the priors) and its t, and the share of samples
labelled optimal with their precision against the ground truth, each restart oriented the way
the expert queries would orient it.

- The oracle start keeps the true split and has the higher held-out gain: the objective is
  right and the random restarts do not reach it (more restarts or a better start would help).
- The oracle start drifts to the same wrong split, or keeps the truth with a lower gain: the
  objective itself prefers another split of these data, and no search can fix that.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
from pathlib import Path

import numpy as np
import torch
from overrides import parse_overrides
from recorded_fleet import load_policies

from hetero_il_ros.bag_io.fleet import load_fleet, load_ground_truth
from hetero_il_ros.bag_io.record import record_fleet
from hetero_il_ros.core.em import RestartResult, Stage1Config, _holdout_mask, _priors, _run_restart, restart_scores
from hetero_il_ros.core.fleet_sim import table6_alphas


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policies", type=Path, required=True)
    parser.add_argument("--test", default="low", choices=["general", "low"])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument(
        "--set", nargs="*", default=[], metavar="FIELD=VALUE", help="Stage1Config changes, e.g. epochs=20 lr=3e-4"
    )
    args = parser.parse_args()
    torch.set_num_threads(1)
    changes = parse_overrides(args.set, Stage1Config)
    optimal, sub = load_policies(args.policies)
    env_id = optimal.metadata["env_id"]
    print(f"{env_id}, {args.test} test, 6 x 5000, Stage1Config changes: {changes or 'none'}")
    print("| seed | restart | start | α̂ | held-out gain (t) | accepted | labelled optimal | precision | picked |")
    print("|---" * 9 + "|")
    for seed in args.seeds:
        dataset, truth = record(env_id, optimal, sub, args.test, seed)
        true_alpha = truth.realised_alphas(dataset)
        label = np.concatenate(truth.aligned(dataset))
        x, _ = dataset.features()
        config = Stage1Config(model="paper", seed=seed, **changes)  # restarts of Algorithm 1 itself
        heldout, mu = _holdout_mask(dataset, config), _priors(dataset, config)
        # the oracle start: alpha ~ U(a, a) for the true a (numpy draws elementwise), all else the same
        oracle = dataclasses.replace(config, alpha_init=(true_alpha, true_alpha))
        runs = [(_run_restart(r, dataset, x, heldout, mu, config, _quiet), "random") for r in range(config.restarts)]
        runs.append((_run_restart(config.restarts, dataset, x, heldout, mu, oracle, _quiet), "true α"))
        accepted = [res for res, _ in runs[:-1] if res.accepted]
        picked = max(accepted, key=lambda res: res.heldout_gain).restart if accepted else None
        for res, start in runs:
            said = _labels(res, dataset, x, config)
            if (said == label).mean() < 0.5:  # flipped: the expert queries would turn it round
                said = ~said
            precision = (said & label).sum() / max(said.sum(), 1)
            print(
                f"| {seed} | {res.restart} | {start} | {np.round(res.alpha, 3).tolist()} | "
                f"{res.heldout_gain:.4f} ({res.heldout_t:.1f}) | {'yes' if res.accepted else 'no'} | "
                f"{said.mean():.3f} | {precision:.3f} | {'yes' if res.restart == picked else ''} |",
                flush=True,
            )
        print(f"| {seed} | | truth | {np.round(true_alpha, 3).tolist()} | | | {label.mean():.3f} | 1 | |", flush=True)


def record(env_id: str, optimal, sub, test: str, seed: int):
    """A Table 6 fleet as bench/stage1 records it, and its ground truth (no fit: this script fits)."""
    with tempfile.TemporaryDirectory() as tmp:
        fleet = record_fleet(env_id, optimal, [sub], table6_alphas(6, test), 5000, Path(tmp) / "fleet", seed=seed)
        dataset, recordings, _ = load_fleet(fleet)
        return dataset, load_ground_truth(fleet, recordings)


def _quiet(*_) -> None:
    pass


def _labels(res: RestartResult, dataset, x: np.ndarray, config) -> np.ndarray:
    """The restart's final labels as Stage 1 would give them (pooled as configured), before alignment."""
    return np.concatenate(restart_scores(res, dataset, x, config)[2]) > 0.5


if __name__ == "__main__":
    main()
