"""Which of auto's fits to keep on lapsing fleets, rule beside rule, on fits and answers recorded once.

Where auto fits the mixture model (fleets whose skill switches inside episodes) it has three candidate
fits of one fleet: the mixture fit the held-out likelihood ranks first, the one from the other start,
and the consensus fit the mixture replaced. The runs in bench/results/issue12/contested/ were made by
bench/stage1.py at commit 4bc74a8, which asked the expert about contested samples too (drawn where a
rival fit labels otherwise) and recorded each candidate's α̂ and how it reads the answers
(`candidates`), so the rules compare on the same fits and answers, with no refit:

  held-out      the mixture fit with the higher held-out log-likelihood, answers unread;
  confident     that fit, unless the answers do not verify it and the consensus fit labels more of
                the confident samples right (the default: Stage1Result.aligned);
  answers       the candidate whose labels the answers call right on more of the asked samples,
                contested samples included; a tie keeps the held-out choice (4bc74a8's rule, what
                those rows kept; measured no better, so not kept);
  best          the candidate nearest the truth: what no rule can beat.

    .venv/bin/python bench/fit_choice.py bench/results/issue12/contested/*.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

RULES = ("held-out", "confident", "answers", "best")


def choices(candidates: list[dict]) -> dict[str, dict]:
    """Each rule's pick among one row's candidates."""
    mixture = [c for c in candidates if c["heldout_loglik"] is not None]
    heldout = max(mixture, key=lambda c: c["heldout_loglik"])
    consensus = next((c for c in candidates if c["fit"] == "consensus fit"), None)
    confident = heldout
    if consensus is not None and heldout.get("status") != "verified":
        if consensus.get("confident_right", 0) > heldout.get("confident_right", 0):
            confident = consensus
    kept = next(c for c in candidates if c["kept"])
    best = min(candidates, key=lambda c: c["mean_abs_error"])
    return dict(zip(RULES, (heldout, confident, kept, best), strict=True))


def table(rows: list[dict]) -> str:
    lines = [
        "| task | seed | " + " | ".join(RULES) + " | kept | contested asked |",
        "|---|---|" + "---|" * (len(RULES) + 2),
    ]
    errors: dict[str, dict[str, list[float]]] = {}
    for r in sorted(rows, key=lambda r: (r["env"], r["seed"])):
        picked = choices(r["candidates"])
        per_task = errors.setdefault(r["env"], {rule: [] for rule in RULES})
        for rule in RULES:
            per_task[rule].append(picked[rule]["mean_abs_error"])
        cells = " | ".join(f"{picked[rule]['mean_abs_error']:.3f}" for rule in RULES)
        lines.append(f"| {r['env']} | {r['seed']} | {cells} | {picked['answers']['fit']} | {r['contested_asked']} |")
    every = {rule: [e for task in errors.values() for e in task[rule]] for rule in RULES}
    for name, errs in [*sorted(errors.items()), ("all", every)]:
        cells = " | ".join(f"**{np.mean(errs[rule]):.3f}**" for rule in RULES)
        lines.append(f"| {name} | mean of {len(errs['best'])} | {cells} | | |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("results", nargs="+", type=Path, help="bench/stage1.py outputs")
    args = parser.parse_args()
    rows = [r for p in args.results for r in json.loads(p.read_text())["rows"]]
    switched = [r for r in rows if len(r.get("candidates", [])) > 1 and "alpha_hat" in r]
    print(f"{len(switched)} of {len(rows)} rows fitted the mixture with rivals\n")
    print(table(switched))


if __name__ == "__main__":
    main()
