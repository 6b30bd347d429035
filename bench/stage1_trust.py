"""Does Stage 1 refuse or flag what it cannot support, and only that? Seeds of fleets with a known answer.

    .venv/bin/python bench/stage1_trust.py --policies bags/policies/Hopper-v5 --seeds 0 1 2 3 4 5 6 7 8 9 \
        --out bench/results/stage1_trust.json

Kinds of fleet (6 demonstrators; pairs drawn unless said):
  homogeneous         every operator equally skilled (α = 0.5), each failing its own way
                      (per-operator). The issue counts it unidentifiable; for the consensus model it is
                      not (π* is what the operators share, their failures differ), so its α̂ is reported;
  homogeneous-shared  α = 0.5 and one failure shared by all (the paper's π_sub): every operator
                      records the same mixture, so nothing in the data can say which half is optimal;
  no-expert           nobody is ever optimal (α = 0): there is no shared π* to find;
  identifiable        the general levels 0.1 ... 0.9, per-operator failures;
  identifiable-separate  the same levels with whole episodes from one policy (the shipped example
                      fleet's construction): every episode is π*'s or not.
A fit counts as flagged when it is refused (not identifiable) or marked untrusted (core/trust.py);
"cautioned" counts the fits, trusted or not, whose verdict carries a caution (that the operators'
order is not supported, say): not a flag, beside it.
Without --expert nobody answers the alignment queries; with it, the ground truth does (the orientation
vote and the label checks), wrong on each sample with probability --expert-error; where the answers
weigh a fit and its rival per operator (core/rival.py), the rule of taking one fit per operator is
recomputed beside it from the same fits and answers (bench/one_fit.py).
The target: >= 9 in 10 of homogeneous, homogeneous-shared and no-expert flagged, <= 1 in 10 of the
identifiable kinds.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from interval_coverage import COVERAGE, assessed
from one_fit import one_fit_error
from run_meta import run_meta

from hetero_il_ros.bag_io.fleet import load_fleet, load_ground_truth
from hetero_il_ros.bag_io.record import record_fleet
from hetero_il_ros.core.alignment import GroundTruthOracle
from hetero_il_ros.core.atomic import atomic_savez, atomic_write_text
from hetero_il_ros.core.demonstrators import DemonstratorPolicy
from hetero_il_ros.core.em import Stage1Config, fit_stage1
from hetero_il_ros.core.errors import NotIdentifiableError
from hetero_il_ros.core.fleet_sim import suboptimal_policies, table6_alphas
from hetero_il_ros.core.operators import load_calibration
from hetero_il_ros.core.stage1_config import MODELS


@dataclass(frozen=True)
class Kind:
    alphas: Callable[[int], np.ndarray]
    suboptimal: str = "per-operator"  # fleet_sim.suboptimal_policies' kind
    mixture: str = "drawn"  # record_fleet's mode


KINDS = {
    "homogeneous": Kind(lambda m: np.full(m, 0.5)),
    "homogeneous-shared": Kind(lambda m: np.full(m, 0.5), suboptimal="shared"),
    "no-expert": Kind(np.zeros),
    "identifiable": Kind(lambda m: table6_alphas(m, "general")),
    "identifiable-separate": Kind(lambda m: table6_alphas(m, "general"), mixture="separate"),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policies", type=Path, required=True)
    parser.add_argument("--kinds", nargs="+", default=list(KINDS), choices=list(KINDS))
    parser.add_argument("--seeds", type=int, nargs="+", default=list(range(10)))
    parser.add_argument("--samples", type=int, default=2000)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--expert", action="store_true", help="answer the alignment queries from the ground truth")
    parser.add_argument("--expert-error", type=float, default=0.0, help="with --expert: P(an answer is wrong)")
    parser.add_argument(
        "--models", nargs="+", default=["auto"], choices=MODELS, help="each fits every fleet, side by side"
    )
    parser.add_argument(
        "--scores", type=Path, help="also save each fit's per-sample scores and the true labels here (.npz per fit)"
    )
    args = parser.parse_args()
    if args.scores:
        args.scores.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(1)
    optimal = DemonstratorPolicy.load(args.policies / "optimal.safetensors")
    checkpoint = DemonstratorPolicy.load(args.policies / "suboptimal.safetensors")
    calibration = load_calibration(args.policies)
    env_id = optimal.metadata["env_id"]
    rows = []
    for kind in args.kinds:
        for seed in args.seeds:
            spec = KINDS[kind]
            subs = suboptimal_policies(spec.suboptimal, optimal, checkpoint, 6, seed, calibration)
            with tempfile.TemporaryDirectory() as tmp:
                fleet = record_fleet(
                    env_id, optimal, subs, spec.alphas(6), args.samples, Path(tmp) / "f", seed=seed, mode=spec.mixture
                )
                dataset, recordings, _ = load_fleet(fleet)
                labels = load_ground_truth(fleet, recordings)
                truth = labels.realised_alphas(dataset)
            for model in args.models:
                rows.append(_fit_row(kind, seed, model, dataset, labels, truth, args))
                atomic_write_text(args.out, json.dumps({"rows": rows}, indent=1))
    atomic_write_text(args.out, json.dumps({"meta": run_meta(), "rows": rows}, indent=1))
    for model in args.models:
        _table([r for r in rows if r["model_asked"] == model], model, args.kinds)


def _fit_row(kind: str, seed: int, model: str, dataset, labels, truth: np.ndarray, args) -> dict:
    """One fit of one fleet by `model`: its α̂, error, verdict and interval coverage (or its refusal)."""
    row = {"kind": kind, "seed": seed, "model_asked": model, "alpha_true": truth.tolist()}
    expert = GroundTruthOracle(dataset, labels, args.expert_error, seed) if args.expert else None
    try:
        config = Stage1Config(seed=seed, model=model, n_queries=Stage1Config.n_queries if expert else 0)
        t0 = time.monotonic()
        res = fit_stage1(dataset, config, query=expert)
        row["seconds"] = time.monotonic() - t0
        if args.scores:  # for bench/rival_answers.py: what an expert answering any sample would say
            arrays = {"scores": np.concatenate(res.scores), "optimal": np.concatenate(labels.aligned(dataset))}
            arrays.update(sizes=dataset.sizes, alpha_hat=res.alpha, alpha_true=truth)
            atomic_savez(args.scores / f"{kind}_s{seed}_{model}.npz", arrays)
        verdict, plain, covered = assessed(res, dataset, truth)
        row.update(
            alpha_hat=res.alpha.tolist(),
            error=float(np.abs(res.alpha - truth).mean()),
            trust=verdict.summary(),
            flagged=not verdict.trusted,
            cautioned=bool(verdict.cautions),
            flagged_plain=not plain.trusted,
            **covered,
            model=res.config.model,
            model_choice=res.model_choice,
            alignment=res.alignment.status,
            label_precision=res.alignment.label_precision,
            **one_fit_error(res, truth),
        )
    except NotIdentifiableError as err:
        row.update(refused=str(err), flagged=True)
    print(
        f"{kind} seed {seed} {model}: {'FLAGGED' if row['flagged'] else 'trusted'} {row.get('error', 'refused')}",
        file=sys.stderr,
        flush=True,
    )
    return row


def _table(rows: list[dict], model: str, kinds: list[str]) -> None:
    print(f"\nmodel {model}")
    print(
        "| fleet | seeds | refused | untrusted | flagged | cautioned | flagged, plain percentiles | "
        "interval coverage | plain percentiles | no margin |\n|---|---|---|---|---|---|---|---|---|---|"
    )
    for kind in kinds:
        sel = [r for r in rows if r["kind"] == kind]
        refused = sum("refused" in r for r in sel)
        flagged = sum(r["flagged"] for r in sel)
        flagged_plain = sum(r.get("flagged_plain", True) for r in sel)
        cautioned = sum(r.get("cautioned", False) for r in sel)
        coverage = [np.mean([c for r in sel for c in r.get(name, [])] or [np.nan]) for name in COVERAGE]
        print(
            f"| {kind} | {len(sel)} | {refused} | {flagged - refused} | {flagged}/{len(sel)} | "
            f"{cautioned}/{len(sel)} | {flagged_plain}/{len(sel)} | " + " | ".join(f"{c:.2f}" for c in coverage) + " |"
        )
    contested = [r for r in rows if "one_fit_error" in r]
    if contested:
        weighed, one = (np.mean([r[k] for r in contested]) for k in ("error", "one_fit_error"))
        print(
            f"\n{len(contested)} fits with contested operators: mean abs α error {weighed:.4f} weighed by the "
            f"answers, {one:.4f} taking one fit per operator"
        )


if __name__ == "__main__":
    main()
