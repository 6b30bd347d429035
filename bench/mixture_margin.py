"""How far the mixture model's intervals must widen to hold the truth as often as they say, worked out
from stored bench/stage1.py results (core/trust.py: MIXTURE_MARGIN).

    .venv/bin/python bench/mixture_margin.py bench/results/issue12/weighed/lapses_*.json

Every mixture fit of those files stored its per-operator intervals and the margin already added to
them (none before the margin existed), so widening each stored interval by a further m - that margin,
clipped to [0, 1], is exactly the interval assess() gives with margin m. For each candidate m it
prints the share of operators whose interval holds the truth, per task and over all; then, for each
task, the smallest m that makes the other tasks' intervals hold the truth for LEVEL of their operators,
and how often that m holds it on the task left out: the coverage to expect on a task the margin was
not chosen on.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from hetero_il_ros.core.trust import LEVEL, MIXTURE_MARGIN


def misses(paths: list[Path]) -> dict[str, list[tuple[float, float]]]:
    """Per task, for every operator of a mixture fit: (how far its stored interval lies from the truth,
    0 when it holds it; the margin already in that interval)."""
    out: dict[str, list[tuple[float, float]]] = {}
    for path in paths:
        for row in json.loads(path.read_text())["rows"]:
            if row.get("model") != "mixture":
                continue
            trust, truth = row["trust"], np.asarray(row["alpha_true"])
            low, high = np.asarray(trust["low"]), np.asarray(trust["high"])
            gap = np.maximum(low - truth, 0.0) + np.maximum(truth - high, 0.0)
            out.setdefault(row["env"], []).extend((float(g), float(trust.get("margin", 0.0))) for g in gap)
    return out


def covered(entries: list[tuple[float, float]], margin: float) -> float:
    """Share of operators held by intervals widened to `margin` (NaN where some already hold more: a
    bench/stage1.py row keeps their coverage without it as `covered_unwidened`)."""
    if any(stored > margin + 1e-12 for _, stored in entries):
        return float("nan")
    return float(np.mean([gap <= margin - stored + 1e-12 for gap, stored in entries]))


def smallest_margin(entries: list[tuple[float, float]], level: float = LEVEL) -> float:
    """The least margin whose intervals hold the truth for `level` of these operators."""
    needed = sorted(gap + stored for gap, stored in entries)
    return needed[int(np.ceil(level * len(needed))) - 1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("results", type=Path, nargs="+", help="bench/stage1.py result files")
    parser.add_argument("--margins", type=float, nargs="+", default=[0.0, 0.02, 0.03, 0.04, MIXTURE_MARGIN, 0.06])
    args = parser.parse_args()
    by_task = misses(args.results)
    every = [e for entries in by_task.values() for e in entries]
    tasks = sorted(by_task)
    print("| margin | " + " | ".join(tasks) + " | all |")
    print("|---" * (len(tasks) + 2) + "|")
    for m in args.margins:
        if np.isnan(covered(every, m)):  # some intervals already hold a wider margin than m
            print(f"| {m:g} | " + " | ".join("–" for _ in tasks) + " | – (below a stored margin) |")
            continue
        cells = [f"{covered(by_task[t], m):.3f}" for t in tasks]
        held = sum(gap <= m - stored + 1e-12 for gap, stored in every)
        print(f"| {m:g} | " + " | ".join(cells) + f" | {covered(every, m):.3f} ({held}/{len(every)}) |")
    if len(tasks) < 2:
        return
    print(f"\nleft out | margin holding {LEVEL:.0%} of the other tasks | coverage of the task left out")
    for t in tasks:
        rest = [e for u in tasks if u != t for e in by_task[u]]
        m = smallest_margin(rest)
        print(f"{t} | {m:.3f} | {covered(by_task[t], m):.3f} of {len(by_task[t])}")


if __name__ == "__main__":
    main()
