"""Stage 1 benchmark: expertise error, labelling quality and cost on recorded MuJoCo fleets.

    .venv/bin/python bench/stage1.py --policies bags/policies/Hopper-v5 --tests general low \
        --seeds 0 1 2 --variants paper hard-lr1e-3 hybrid-lr1e-3 --out bench/results/stage1_hopper.json

For every (test, seed) a fleet is recorded afresh (Table 6 levels, 6 x 5000 samples by default),
then every variant scores the same fleet in the same run, so the variants compare side by side.
Also measured on each fit: how often n alignment queries (1, 3, 5, 10) settle the orientation
correctly when the expert answers wrongly with probability 0.2 (a perfect oracle is always right).
Prints markdown tables; writes every number to --out.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import sys
import tempfile
import time
from datetime import date
from pathlib import Path

import numpy as np
import torch
from interval_coverage import COVERAGE, assessed
from one_fit import one_fit_error
from run_meta import run_meta

from hetero_il_ros.bag_io.fleet import load_fleet, load_ground_truth
from hetero_il_ros.bag_io.record import record_fleet
from hetero_il_ros.core.alignment import GroundTruthOracle, decide
from hetero_il_ros.core.atomic import atomic_write_text
from hetero_il_ros.core.demonstrators import DemonstratorPolicy
from hetero_il_ros.core.em import Stage1Config, fit_stage1
from hetero_il_ros.core.errors import NotIdentifiableError
from hetero_il_ros.core.fleet_sim import (
    LAPSE_LENGTH,
    MIXTURES,
    SUBOPTIMAL,
    suboptimal_kinds,
    suboptimal_policies,
    table6_alphas,
)
from hetero_il_ros.core.operators import load_calibration

VARIANTS = {  # the paper's model unless a variant names another
    "paper": Stage1Config(model="paper", e_step="hard", pool="sample"),  # Table 13 as written
    "soft": Stage1Config(model="paper", e_step="soft", pool="sample"),
    "hard-lr1e-3": Stage1Config(model="paper", e_step="hard", lr=1e-3, pool="sample"),
    "hybrid-lr1e-3": Stage1Config(model="paper", e_step="hybrid", lr=1e-3, pool="sample"),
    "posterior-lr1e-3": Stage1Config(model="paper", e_step="posterior", lr=1e-3, pool="sample"),
    "soft-lr1e-3": Stage1Config(model="paper", e_step="soft", lr=1e-3, pool="sample"),
    # ours: the paper's settings with f pooled over each episode in the E-step and the labels
    "episode": Stage1Config(model="paper", e_step="hard", pool="episode"),
    "episode-soft": Stage1Config(model="paper", e_step="soft", pool="episode"),
    "episode-hybrid": Stage1Config(model="paper", e_step="hybrid", pool="episode"),
    # core/components.py: optimal, shared and per-operator suboptimal components
    "components": Stage1Config(model="components", pool="episode"),
    "components-lr1e-3": Stage1Config(model="components", pool="episode", lr=1e-3),
    # core/consensus.py: π* is what every operator shares; auto: it or the paper's, by held-out fit
    "consensus": Stage1Config(model="consensus", pool="episode"),
    "auto": Stage1Config(model="auto", pool="episode"),
    # the default in float32 arithmetic where auto trains in bfloat16 (core/precision.py)
    "auto-float32": Stage1Config(model="auto", pool="episode", precision="float32"),
    "auto-markov": Stage1Config(model="auto", pool="markov"),
    # core/mixture.py: shared π* and each operator's own alternative, by action given state, skill chain
    "mixture": Stage1Config(model="mixture"),
}
MIXTURE_NOTE = {
    "per_step": ", switching per step",
    "drawn": ", pairs drawn",
    "lapses": ", lapses",
}  # "separate" is the unmarked default
# The paper's figures (its -v4 tasks), printed beside ours. Table 3: mean abs α error, 6 demonstrators.
PAPER_ERROR = {
    "general": {
        "Ant": "2.67e-4",
        "HalfCheetah": "2.00e-5",
        "Hopper": "3.83e-3",
        "Swimmer": "2.00e-5",
        "Walker2d": "3.27e-4",
    },
    "low": {
        "Ant": "9.65e-2",
        "HalfCheetah": "3.67e-2",
        "Hopper": "1.05e-1",
        "Swimmer": "2.81e-2",
        "Walker2d": "1.34e-1",
    },
}
PAPER_ERROR_BY_M = {  # Table 11, Ant only: the number of demonstrators
    "general": {2: "9.60e-4", 4: "4.50e-4", 6: "2.67e-4", 8: "2.50e-4"},
    "low": {2: "1.40e-1", 4: "5.77e-2", 6: "9.65e-2", 8: "2.31e-2"},
}
PAPER_STAGE1_ACC_PREC = {  # Table 4 / 8, Stage 1 rows (Hopper is not reported there)
    "general": {
        "Ant": "0.9991 / 0.9989",
        "HalfCheetah": "1.0000 / 1.0000",
        "Swimmer": "1.0000 / 1.0000",
        "Walker2d": "0.9992 / 0.9990",
    },
    "low": {
        "Ant": "0.9033 / 0.5178",
        "HalfCheetah": "0.9633 / 0.7368",
        "Swimmer": "0.9719 / 0.7884",
        "Walker2d": "0.8639 / 0.4301",
    },
}


def paper_figures(env: str, test: str, m: int) -> tuple[str, str]:
    """(error, accuracy / precision) the paper reports for this task, test and fleet size, or '-'."""
    task = env.split("-")[0]
    if m == 6:
        error = PAPER_ERROR.get(test, {}).get(task, "-")
    else:
        error = PAPER_ERROR_BY_M.get(test, {}).get(m, "-") if task == "Ant" else "-"
    acc_prec = PAPER_STAGE1_ACC_PREC.get(test, {}).get(task, "-") if m == 6 else "-"
    return error, acc_prec


def confusion(scores: list[np.ndarray], labels: list[np.ndarray]) -> dict[str, float]:
    pred, true = np.concatenate(scores) > 0.5, np.concatenate(labels)
    tp, tn = int((pred & true).sum()), int((~pred & ~true).sum())
    fp, fn = int((pred & ~true).sum()), int((~pred & true).sum())
    return {
        "TP": tp,
        "TN": tn,
        "FP": fp,
        "FN": fn,
        "accuracy": (tp + tn) / len(pred),
        "precision": tp / max(tp + fp, 1),
    }


def operator_confusion(scores: list[np.ndarray], labels: list[np.ndarray]) -> list[list[int]]:
    """Per operator, [TP, FP, FN, TN] of its labels (f > 0.5 called optimal) against the truth: what a
    check of its samples would find (bench/operator_checks.py)."""
    out = []
    for s, true in zip(scores, labels, strict=True):
        pred, true = np.asarray(s) > 0.5, np.asarray(true, dtype=bool)
        out.append(
            [int(np.sum(pred & true)), int(np.sum(pred & ~true)), int(np.sum(~pred & true)), int(np.sum(~pred & ~true))]
        )
    return out


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    """Rank correlation of the estimated and the true expertise over the operators (ties by order)."""
    ra, rb = np.argsort(np.argsort(a)), np.argsort(np.argsort(b))
    return float(np.corrcoef(ra, rb)[0, 1])


def query_ablation(result, dataset, oracle, truly_aligned: bool, trials: int, rng) -> dict[int, float]:
    """P(orientation right after the vote) for n queries and an expert wrong 20% of the time."""
    out = {}
    for n in (1, 3, 5, 10):
        right = 0
        for t in range(trials):
            queries = result.alignment_queries(dataset, n) if t == 0 else _resample(result, dataset, n, rng)
            answers = [a if rng.random() > 0.2 else not a for a in oracle(queries)]
            flipped = decide(queries, answers).flipped
            right += flipped != truly_aligned
        out[n] = right / trials
    return out


def _resample(result, dataset, n, rng):
    from hetero_il_ros.core.alignment import select_queries

    return select_queries(dataset, result.scores, n, rng)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policies", type=Path, help="the task's optimal/suboptimal checkpoints (required to run)")
    parser.add_argument("--tests", nargs="+", default=["general", "low"])
    parser.add_argument("--demonstrators", type=int, nargs="+", default=[6])
    parser.add_argument("--samples", type=int, default=5000)
    parser.add_argument(
        "--suboptimal",
        nargs="+",
        default=["shared"],
        choices=SUBOPTIMAL,
        help="fleets with one shared π_sub, and/or each operator suboptimal in its own way (core/operators.py, "
        "calibrated by the policies folder's operators.json)",
    )
    parser.add_argument(
        "--mixture",
        nargs="+",
        default=["separate"],
        choices=MIXTURES,
        help="separate: whole episodes of π* or π_sub; drawn: pairs drawn from 10x as many rollout steps (the "
        "paper's); per_step: switching policy at random steps; lapses: a good/bad Markov chain per operator",
    )
    parser.add_argument(
        "--lapse-length",
        type=float,
        default=LAPSE_LENGTH,
        help="--mixture lapses: mean good-run length in steps (default %(default)s)",
    )
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument("--query-trials", type=int, default=200)
    parser.add_argument(
        "--expert-error", type=float, default=0.0, help="P(an answer of the fit's expert is wrong): a careless expert"
    )
    parser.add_argument(
        "--stochastic",
        action=argparse.BooleanOptionalAction,
        default=False,
        help="record with actions sampled from the policies' Gaussians instead of their means",
    )
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--merge", type=Path, nargs="+", metavar="STAGE1_JSON", help="report these as one run")
    args = parser.parse_args()
    if args.merge:
        merge(args.merge, args.out)
        return
    if args.policies is None:
        parser.error("--policies is required unless --merge is given")
    torch.set_num_threads(1)

    optimal = DemonstratorPolicy.load(args.policies / "optimal.safetensors")
    sub = DemonstratorPolicy.load(args.policies / "suboptimal.safetensors")
    env_id = optimal.metadata["env_id"]
    calibration = load_calibration(args.policies) if "per-operator" in args.suboptimal else None
    rows = []
    for test, kind, mixture in itertools.product(args.tests, args.suboptimal, args.mixture):
        for m in args.demonstrators:
            alphas = table6_alphas(m, test)
            for seed in args.seeds:
                with tempfile.TemporaryDirectory() as tmp:
                    t0 = time.monotonic()
                    subs = suboptimal_policies(kind, optimal, sub, m, seed, calibration)
                    record_fleet(
                        env_id,
                        optimal,
                        subs,
                        alphas,
                        args.samples,
                        Path(tmp) / "fleet",
                        seed=seed,
                        stochastic=args.stochastic,
                        mode=mixture,
                        lapse_length=args.lapse_length,
                    )
                    record_s = time.monotonic() - t0
                    dataset, recs, _ = load_fleet(Path(tmp) / "fleet")
                    truth = load_ground_truth(Path(tmp) / "fleet", recs)
                labels = truth.aligned(dataset)
                true_alpha = truth.realised_alphas(dataset)
                oracle = GroundTruthOracle(dataset, truth)  # the query ablation adds its own errors
                expert = GroundTruthOracle(dataset, truth, args.expert_error, seed)
                for name in args.variants:
                    cfg = dataclasses.replace(VARIANTS[name], seed=seed)
                    row = {
                        "env": env_id,
                        "test": test,
                        "suboptimal": kind,
                        "mixture": mixture,
                        "demonstrators": m,
                        "seed": seed,
                        "variant": name,
                        "record_s": record_s,
                        "alpha_true": true_alpha.tolist(),
                        "operator_kinds": suboptimal_kinds(kind, m, seed, calibration),
                    }
                    try:
                        res = fit_stage1(dataset, cfg, query=expert)
                    except NotIdentifiableError as err:
                        row.update(refused=str(err))
                        rows.append(row)
                        label = f"{test}/{kind}/{mixture} m={m} seed={seed} {name}"
                        print(f"{label}: REFUSED: {err}", file=sys.stderr, flush=True)
                        atomic_write_text(args.out, json.dumps({"rows": rows}, indent=1))
                        continue
                    err = np.abs(res.alpha - true_alpha)
                    aligned = res.alignment.answered
                    trust, plain, covered = assessed(res, dataset, true_alpha)
                    row.update(
                        alpha_hat=res.alpha.tolist(),
                        mean_abs_error=float(err.mean()),
                        spearman=spearman(res.alpha, true_alpha),
                        trust=trust.summary(),
                        **covered,
                        trusted_plain=plain.trusted,
                        alignment=res.alignment.status,
                        label_precision=res.alignment.label_precision,
                        model=res.config.model,
                        model_choice=res.model_choice,
                        **confusion(res.scores, labels),
                        operator_confusion=operator_confusion(res.scores, labels),
                        restart_s=res.timing["restart_s"],
                        total_s=res.timing["total_s"],
                        restarts_accepted=sum(r.accepted for r in res.restarts),
                        homogeneity=res.homogeneity,
                        heldout_t=[r.heldout_t for r in res.restarts],
                    )
                    row.update(one_fit_error(res, true_alpha))
                    if "alpha_one_fit" in row:
                        row["one_fit_spearman"] = spearman(np.array(row["alpha_one_fit"]), true_alpha)
                    if aligned:
                        truly = np.abs(res.alpha - true_alpha).mean() < np.abs(1 - res.alpha - true_alpha).mean()
                        row["query_ablation"] = query_ablation(
                            res, dataset, oracle, truly, args.query_trials, np.random.default_rng(seed)
                        )
                    rows.append(row)
                    print(
                        f"{test}/{kind}/{mixture} m={m} seed={seed} {name}: err {err.mean():.4f} "
                        f"spearman {row['spearman']:.2f} prec {row['precision']:.3f} "
                        f"covered {sum(row['covered'])}/{m} {'trusted' if trust.trusted else 'UNTRUSTED'} "
                        f"{row['total_s']:.0f}s",
                        file=sys.stderr,
                        flush=True,
                    )
                    atomic_write_text(args.out, json.dumps({"rows": rows}, indent=1))
    meta = run_meta()
    atomic_write_text(args.out, json.dumps({"meta": meta, "rows": rows}, indent=1))
    print(summarise(rows))


def merge(paths: list[Path], out: Path) -> None:
    """One report from several runs (e.g. a cell rerun after an interruption); commands kept in order."""
    loaded = [json.loads(p.read_text()) for p in paths]
    rows = [r for d in loaded for r in d["rows"]]
    commands = [
        d.get("meta", {}).get("command", f"{p}: no meta (run interrupted)") for p, d in zip(paths, loaded, strict=True)
    ]
    meta = {"merged_from": [str(p) for p in paths], "commands": commands, "date": date.today().isoformat()}
    atomic_write_text(out, json.dumps({"meta": meta, "rows": rows}, indent=1))
    print(summarise(rows))


def _share(hits: list[bool]) -> str:
    return f"{np.mean(hits):.2f} ({sum(hits)}/{len(hits)})" if hits else "-"


def summarise(rows: list[dict]) -> str:
    lines = [
        "| task | test | π_sub | m | variant | seeds | mean abs α error (mean ± std over seeds) | paper | "
        "Spearman (mean) | accuracy / precision | paper | 90 % interval coverage | plain percentiles | no margin | "
        "untrusted | plain percentiles | TP / TN / FP / FN (mean) | Stage 1 s (total) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]

    def key(r: dict) -> tuple:
        kind = r.get("suboptimal", "shared") + MIXTURE_NOTE.get(r.get("mixture", "separate"), "")
        return r["env"], r["test"], kind, r["demonstrators"], r["variant"]

    for k in sorted({key(r) for r in rows}, key=str):
        env, test, kind, m, variant = k
        paper_error, paper_acc_prec = paper_figures(env, test, m)
        head = f"| {env} | {test} | {kind} | {m} | {variant} |"
        sel = [r for r in rows if key(r) == k]
        ok = [r for r in sel if "refused" not in r]
        if not ok:
            lines.append(
                f"{head} {len(sel)} | refused ({len(sel)}/{len(sel)}) | {paper_error} | | | {paper_acc_prec} | "
                f"| | | {len(sel)}/{len(sel)} (refused) | | | |"
            )
            continue
        e = np.array([r["mean_abs_error"] for r in ok])
        counts = " / ".join(f"{np.mean([r[c] for r in ok]):.0f}" for c in ("TP", "TN", "FP", "FN"))
        coverage, coverage_plain, coverage_unwidened = (_share([c for r in ok for c in r.get(n, [])]) for n in COVERAGE)
        flagged = sum(1 for r in sel if "refused" in r or not r.get("trust", {}).get("trusted", True))
        plain = [r for r in ok if "trusted_plain" in r]
        flagged_plain = f"{sum(not r['trusted_plain'] for r in plain)}/{len(plain)}" if plain else "-"
        spear = [r["spearman"] for r in ok if "spearman" in r]
        lines.append(
            f"{head} {len(sel)} | {e.mean():.4f} ± {e.std():.4f}"
            f"{f' ({len(sel) - len(ok)} refused)' if len(ok) < len(sel) else ''} | {paper_error} | "
            f"{np.mean(spear) if spear else float('nan'):.2f} | "
            f"{np.mean([r['accuracy'] for r in ok]):.4f} / {np.mean([r['precision'] for r in ok]):.4f} | "
            f"{paper_acc_prec} | {coverage} | {coverage_plain} | {coverage_unwidened} | {flagged}/{len(sel)} | "
            f"{flagged_plain} | {counts} | "
            f"{np.mean([r['total_s'] for r in ok]):.1f} |"
        )
    contested = [r for r in rows if "alpha_one_fit" in r]
    if contested:
        lines += [
            "",
            "| task | variant | fleets contested | mean abs α error: weighed by the answers / one fit | "
            "Spearman: weighed / one fit |",
            "|---|---|---|---|---|",
        ]
        for env, variant in sorted({(r["env"], r["variant"]) for r in contested}):
            sel = [r for r in contested if (r["env"], r["variant"]) == (env, variant)]
            weighed, one = (np.mean([r[k] for r in sel]) for k in ("mean_abs_error", "one_fit_error"))
            spear = (np.mean([r[k] for r in sel]) for k in ("spearman", "one_fit_spearman"))
            spearmen = " / ".join(f"{x:.2f}" for x in spear)
            lines.append(f"| {env} | {variant} | {len(sel)} | {weighed:.4f} / {one:.4f} | {spearmen} |")
    qa = [r for r in rows if "query_ablation" in r]
    if qa:
        lines += ["", "| queries n | P(orientation right), expert wrong 20% of the time |", "|---|---|"]
        for n in ("1", "3", "5", "10"):
            vals = [r["query_ablation"][n] if n in r["query_ablation"] else r["query_ablation"][int(n)] for r in qa]
            lines.append(f"| {n} | {np.mean(vals):.3f} |")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
