"""What label checks drawn per operator would do to α̂, worked out from stored bench/stage1.py results
without asking anyone: their expected effect for any number k of checks.

    .venv/bin/python bench/operator_checks.py bench/results/issue12/operator_checks/lapses_*.json

Today's label checks (core/alignment.py) are drawn from each label across the whole fleet, so they
measure the fleet's precision, not any operator's; and where both fits of a lapsing fleet call an
operator's failures optimal alike, no answer reaches them (core/rival.py weighs only where the two
part). Drawn per operator instead, k from the samples its fit calls optimal and k from those it
calls suboptimal, the answers estimate that operator's own share of truly optimal samples in each
label, p and q, and so its α directly:

    α = c · p + (1 - c) · q,   c = the share of its samples called optimal.

Every row stores, per operator, how many of its samples the fit calls optimal and suboptimal and how
many of each truly are (`operator_confusion`), so the answers of a perfect expert on k random samples
of a label are Binomial(k, p) and Binomial(k, q) (drawn with replacement: the labels hold thousands),
and the expected error of any rule follows exactly, summed over every outcome. An expert wrong with
probability e confirms with probability p(1 - e) + (1 - p)e (--expert-error). Rules, per operator:

- fit: α̂ as stored (no checks);
- checks: c · p̂ + (1 - c) · q̂ from the answers alone;
- shrunk: the fit's α̂ and the checks' estimate weighed a0 : k, a prior of a0 answers' worth (--prior)
  on the fit.
"""

from __future__ import annotations

import argparse
import json
from math import comb
from pathlib import Path

import numpy as np


def binomial(k: int, p: float) -> np.ndarray:
    """P(j of k) for j = 0..k."""
    return np.array([comb(k, j) * p**j * (1 - p) ** (k - j) for j in range(k + 1)])


def expected_errors(
    cells: list[int], alpha_hat: float, k: int, prior: float, expert_error: float
) -> tuple[float, float, float]:
    """One operator's expected |α̃ - α| for the fit, the checks alone and the shrunk estimate, with k
    checks of each label; `cells` is its [TP, FP, FN, TN]."""
    tp, fp, fn, tn = cells
    n = tp + fp + fn + tn
    truth, called = (tp + fn) / n, (tp + fp) / n
    p = tp / (tp + fp) if tp + fp else 0.0
    q = fn / (fn + tn) if fn + tn else 0.0
    seen_p = p * (1 - expert_error) + (1 - p) * expert_error
    seen_q = q * (1 - expert_error) + (1 - q) * expert_error
    kp, kq = (k if tp + fp else 0), (k if fn + tn else 0)  # a label nobody has is not checked
    checks = shrunk = 0.0
    for x, px in enumerate(binomial(kp, seen_p)):
        for y, py in enumerate(binomial(kq, seen_q)):
            estimate = called * (x / kp if kp else 0.0) + (1 - called) * (y / kq if kq else 0.0)
            both = (prior * alpha_hat + k * estimate) / (prior + k)
            checks += px * py * abs(estimate - truth)
            shrunk += px * py * abs(both - truth)
    return abs(alpha_hat - truth), checks, shrunk


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("results", type=Path, nargs="+", help="bench/stage1.py result files with operator_confusion")
    parser.add_argument("--k", type=int, nargs="+", default=[3, 5, 10], help="checks of each label per operator")
    parser.add_argument("--prior", type=float, nargs="+", default=[5.0, 10.0], help="answers' worth of the fit")
    parser.add_argument("--expert-error", type=float, default=0.0, help="P(the expert answers wrongly)")
    args = parser.parse_args()
    rows = [
        r
        for path in args.results
        for r in json.loads(path.read_text())["rows"]
        if "operator_confusion" in r and "refused" not in r
    ]
    tasks = sorted({r["env"] for r in rows})
    print(f"{len(rows)} fits; expert wrong with probability {args.expert_error:g}; mean abs α error per task")
    print("| rule | answers per fleet | " + " | ".join(tasks) + " | all |")
    print("|---" * (len(tasks) + 3) + "|")
    fit = {t: [] for t in tasks}
    for r in rows:
        fit[r["env"]].extend(abs(a - b) for a, b in zip(r["alpha_hat"], r["alpha_true"], strict=True))
    cells = [f"{np.mean(fit[t]):.3f}" for t in tasks]
    print("| fit | 0 | " + " | ".join(cells) + f" | {np.mean([e for t in tasks for e in fit[t]]):.3f} |")
    for k in args.k:
        for prior in [0.0, *args.prior]:
            errors = {t: [] for t in tasks}
            for r in rows:
                for cell, hat in zip(r["operator_confusion"], r["alpha_hat"], strict=True):
                    _, alone, shrunk = expected_errors(cell, hat, k, prior, args.expert_error)
                    errors[r["env"]].append(alone if prior == 0 else shrunk)
            name = f"checks, k = {k}" if prior == 0 else f"shrunk, k = {k}, prior {prior:g}"
            answers = 2 * k * len(rows[0]["alpha_true"])
            every = np.mean([e for t in tasks for e in errors[t]])
            cells = [f"{np.mean(errors[t]):.3f}" for t in tasks]
            print(f"| {name} | {answers} | " + " | ".join(cells) + f" | {every:.3f} |")


if __name__ == "__main__":
    main()
