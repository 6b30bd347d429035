"""What label checks drawn per operator would do to α̂, worked out from stored bench/stage1.py results
without asking anyone: their expected effect for any number k of checks.

    .venv/bin/python bench/operator_checks.py bench/results/issue12/operator_checks/lapses_*.json

Today's label checks (core/alignment.py) are drawn from each label across the whole fleet, so they
measure the fleet's precision, not any operator's; and where both fits of a lapsing fleet call an
operator's failures optimal alike, no answer reaches them (core/rival.py weighs only where the two
part). Drawn per operator instead, k from the samples its fit calls optimal and k from those it
calls suboptimal, the answers estimate that operator's own share of truly optimal samples in each
label, p and q, and so its α directly (a stratified estimate, the fit's labels the strata):

    α = c · p + (1 - c) · q,   c = the share of its samples called optimal.

Every row stores, per operator, how many of its samples the fit calls optimal and suboptimal and how
many of each truly are (`operator_confusion`), so the answers of a perfect expert on k random samples
of a label are Binomial(k, p) and Binomial(k, q) (drawn with replacement: the labels hold thousands),
and the expected error of any rule follows exactly, summed over every outcome. An expert wrong with
probability e confirms with probability p(1 - e) + (1 - p)e (--expert-error). Rules, per operator:

- fit: α̂ as stored (no checks);
- checks: K answers per operator (--answers), split equally between its two labels or in proportion
  to their sizes, and α̃ = c · p̂ + (1 - c) · q̂ from the answers, weighed against the fit's α̂ as a
  prior of a0 answers' worth (--prior; 0: the answers alone).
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


def allocate(cells: list[int], answers: int, split: str) -> tuple[int, int]:
    """How many of an operator's `answers` check the samples its fit calls optimal and how many those
    called suboptimal: `equal` halves them, `proportional` follows the two labels' shares (at least
    one each where both labels have samples)."""
    tp, fp, fn, tn = cells
    called, rest = tp + fp, fn + tn
    if not called or not rest:
        return (answers, 0) if called else (0, answers)
    if split == "equal":
        return answers // 2, answers - answers // 2
    k = min(max(1, round(answers * called / (called + rest))), answers - 1)
    return k, answers - k


def expected_errors(cells: list[int], alpha_hat: float, kp: int, kq: int, prior: float, expert_error: float) -> float:
    """One operator's expected |α̃ - α|, with kp checks of the samples its fit calls optimal and kq of
    the rest, α̃ the fit's α̂ and the checks' estimate weighed prior : kp + kq; `cells` is its
    [TP, FP, FN, TN]."""
    tp, fp, fn, tn = cells
    n = tp + fp + fn + tn
    truth, called = (tp + fn) / n, (tp + fp) / n
    p = tp / (tp + fp) if tp + fp else 0.0
    q = fn / (fn + tn) if fn + tn else 0.0
    seen_p = p * (1 - expert_error) + (1 - p) * expert_error
    seen_q = q * (1 - expert_error) + (1 - q) * expert_error
    error = 0.0
    for x, px in enumerate(binomial(kp, seen_p)):
        for y, py in enumerate(binomial(kq, seen_q)):
            # a label with no check keeps the fit's reading of it: all optimal, or none
            estimate = called * (x / kp if kp else 1.0) + (1 - called) * (y / kq if kq else 0.0)
            error += px * py * abs((prior * alpha_hat + (kp + kq) * estimate) / (prior + kp + kq) - truth)
    return error


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("results", type=Path, nargs="+", help="bench/stage1.py result files with operator_confusion")
    parser.add_argument("--answers", type=int, nargs="+", default=[4, 6, 10], help="checks per operator")
    parser.add_argument("--prior", type=float, nargs="+", default=[0.0, 5.0, 10.0], help="answers' worth of the fit")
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
    for answers in args.answers:
        for split in ("equal", "proportional"):
            for prior in args.prior:
                errors = {t: [] for t in tasks}
                for r in rows:
                    for cell, hat in zip(r["operator_confusion"], r["alpha_hat"], strict=True):
                        kp, kq = allocate(cell, answers, split)
                        errors[r["env"]].append(expected_errors(cell, hat, kp, kq, prior, args.expert_error))
                name = f"{answers} per operator, {split}, prior {prior:g}"
                per_fleet = answers * len(rows[0]["alpha_true"])
                every = np.mean([e for t in tasks for e in errors[t]])
                cells = [f"{np.mean(errors[t]):.3f}" for t in tasks]
                print(f"| {name} | {per_fleet} | " + " | ".join(cells) + f" | {every:.3f} |")


if __name__ == "__main__":
    main()
