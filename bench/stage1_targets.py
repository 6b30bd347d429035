"""Issue 12's targets in one table: every construction and task, from `bench/stage1.py` results.

    .venv/bin/python bench/stage1_targets.py bench/results/issue12/summed/drawn_*.json \
        bench/results/issue12/lapses/*_consensus_start*.json bench/results/issue12/shared/*.json

Reads the rows of the given results (one variant, `auto` unless --variant says otherwise) and
prints, per construction and task, the mean over seeds of the mean abs α error, Spearman over
operators and Stage 1 precision, each beside its target with the margin by which it is met or
missed. A row counted twice (same task, construction, test, seed) is taken from the file given
last, so a re-run replaces the run before it. A refused fit counts as a miss of every target; the
means are over the fits that were made.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass(frozen=True)
class Target:
    """One row of the issue's target table: the worst mean error, the least Spearman and precision."""

    error: float
    spearman: float
    precision: float


TARGETS = {  # (suboptimal, mixture, test) -> the targets
    ("per-operator", "drawn", "general"): Target(0.05, 0.95, 0.9),
    ("per-operator", "drawn", "low"): Target(0.05, 0.8, 0.8),
    ("per-operator", "lapses", "general"): Target(0.05, 0.95, 0.85),
    ("shared", "drawn", "general"): Target(1e-3, 1.0, 0.9),
    ("shared", "drawn", "low"): Target(0.02, 1.0, 0.9),
}
NAMES = {
    ("per-operator", "drawn"): "per-operator failures, drawn pairs",
    ("per-operator", "lapses"): "per-operator failures, lapses (L = 20)",
    ("shared", "drawn"): "shared π_sub (paper), drawn pairs",
}


def load_rows(paths: list[Path], variant: str) -> dict[tuple, dict]:
    """The rows of `variant` keyed by (suboptimal, mixture, test, env, seed); later files win."""
    rows: dict[tuple, dict] = {}
    for path in paths:
        for r in json.loads(path.read_text())["rows"]:
            if "variant" not in r:
                raise SystemExit(f"{path}: a row without a variant: not a bench/stage1.py result")
            if r["variant"] != variant or r.get("demonstrators", 6) != 6:
                continue
            key = (r.get("suboptimal", "shared"), r.get("mixture", "separate"), r["test"], r["env"], r["seed"])
            rows[key] = r | {"source": str(path)}
    return rows


def _margin(value: float, bound: float, at_most: bool, digits: int, refused: int) -> str:
    """'met' or 'missed by x' for `value` against `bound`; missed whenever a fit was refused, since a
    refusal gives the user no estimate, with the margin of the fits that were made beside it."""
    gap = value - bound if at_most else bound - value
    margin = "met" if gap <= 1e-12 else f"missed by {gap:.{digits}f}"
    return f"missed: {refused} refused (fitted: {margin})" if refused else margin


def table(rows: dict[tuple, dict]) -> str:
    lines = [
        "| construction | levels | task | seeds | mean abs α error | target | Spearman | target | precision | target "
        "| flagged | results |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    cells = sorted({k[:4] for k in rows})
    for sub, mixture, test, env in cells:
        target = TARGETS.get((sub, mixture, test))
        if target is None:
            continue
        sel = [r for k, r in sorted(rows.items()) if k[:4] == (sub, mixture, test, env)]
        fitted = [r for r in sel if "refused" not in r]
        refused = len(sel) - len(fitted)
        flagged = refused + sum(not r.get("trust", {}).get("trusted", True) for r in fitted)
        sources = ", ".join(sorted({f"`{Path(r['source']).name}`" for r in sel}))
        if not fitted:
            lines.append(
                f"| {NAMES[(sub, mixture)]} | {test} | {env} | {len(sel)} | refused | ≤ {target.error:g} | | "
                f"≥ {target.spearman:g} | | ≥ {target.precision:g} | {flagged}/{len(sel)} | {sources} |"
            )
            continue
        error = float(np.mean([r["mean_abs_error"] for r in fitted]))
        spearman = float(np.mean([r["spearman"] for r in fitted]))
        precision = float(np.mean([r["precision"] for r in fitted]))
        note = f" ({refused} refused)" if refused else ""
        digits = 4 if target.error < 0.01 else 3
        lines.append(
            f"| {NAMES[(sub, mixture)]} | {test} | {env} | {len(sel)}{note} | {error:.{digits}f} | "
            f"≤ {target.error:g}: {_margin(error, target.error, True, digits, refused)} | {spearman:.2f} | "
            f"≥ {target.spearman:g}: {_margin(spearman, target.spearman, False, 2, refused)} | {precision:.3f} | "
            f"≥ {target.precision:g}: {_margin(precision, target.precision, False, 3, refused)} | "
            f"{flagged}/{len(sel)} | "
            f"{sources} |"
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("results", type=Path, nargs="+", help="bench/stage1.py result files, oldest first")
    parser.add_argument("--variant", default="auto", help="the variant to tabulate (default %(default)s)")
    args = parser.parse_args()
    print(table(load_rows(args.results, args.variant)))


if __name__ == "__main__":
    main()
