"""What the label checks (core/alignment.py) would flag, worked out from stored bench/stage1.py results:
their expected effect on fits stored before they existed, and for any number k of checks.

    .venv/bin/python bench/precision_queries_offline.py \
        bench/results/issue12/stage1_{HalfCheetah,Hopper,Swimmer,Walker2d}-v5_drawn.json \
        bench/results/issue12/summed/drawn_*.json bench/results/issue12/lapses/*_consensus_start*.json \
        bench/results/issue12/expanded/lapses_*.json bench/results/issue12/shared/shared_*.json

The alignment queries ask about each label's most confident samples, which settles f's orientation
but not whether the samples called optimal are mostly optimal: a fit can call a third of π_sub's
samples optimal and still have its confident ones right. The label checks, k samples drawn at
random from all those called optimal, measure the labels' precision. With a perfect expert, a rule that
flags a fit when fewer than half of the k are confirmed flags it with probability
P(Binomial(k, precision) < k/2), and every stored result records its precision, so the rule's
expected effect on every stored fit follows without fitting anything. An expert wrong with
probability e confirms a sample with probability precision·(1−e) + (1−precision)·e (--expert-error).
The results are read as bench/stage1_targets.py reads them (its files, its `auto` rows, the file
given last winning), so the two tables count the same fits; a refused fit has no labels to ask
about and is left out.
"""

from __future__ import annotations

import argparse
from math import comb
from pathlib import Path

from stage1_targets import load_rows

from hetero_il_ros.core.alignment import MIN_LABEL_PRECISION


def flag_probability(precision: float, k: int) -> float:
    """P(the label checks flag a fit: under MIN_LABEL_PRECISION of k random 'called optimal' samples
    confirmed, each with P `precision`)."""
    return sum(
        comb(k, j) * precision**j * (1 - precision) ** (k - j) for j in range(k + 1) if j / k < MIN_LABEL_PRECISION
    )


def confirmed(fit: dict, expert_error: float) -> float:
    """P(the expert confirms one random sample this fit calls optimal)."""
    return fit["precision"] * (1 - expert_error) + (1 - fit["precision"]) * expert_error


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("results", type=Path, nargs="+", help="bench/stage1.py result files, oldest first")
    parser.add_argument("--k", type=int, nargs="+", default=[3, 5, 7], help="random queries per fit")
    parser.add_argument("--expert-error", type=float, default=0.0, help="P(the expert answers wrongly)")
    args = parser.parse_args()
    fits = {key: r for key, r in load_rows(args.results, "auto").items() if "refused" not in r}
    right = [r for r in fits.values() if r["mean_abs_error"] < 0.05]
    wrong = [r for r in fits.values() if r["mean_abs_error"] >= 0.15]
    groups = (right, wrong, [r for r in wrong if r.get("trust", {}).get("trusted")])
    print("| k | fits within 0.05 of the truth: expected flagged | fits off by ≥ 0.15 | of them trusted when stored |")
    print("|---|---|---|---|")
    for k in args.k:
        cells = [sum(flag_probability(confirmed(r, args.expert_error), k) for r in group) for group in groups]
        sizes = tuple(map(len, groups))
        print("| " + " | ".join([str(k)] + [f"{c:.2f} of {n}" for c, n in zip(cells, sizes, strict=True)]) + " |")


if __name__ == "__main__":
    main()
