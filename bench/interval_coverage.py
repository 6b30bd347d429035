"""Whether each operator's interval holds the truth, three ways, for the benchmarks' rows: as the
verdict gives it, with the bootstrap's plain percentiles, and without the mixture model's margin
(core/trust.py), so one run shows what the expanded level and the margin each add."""

from __future__ import annotations

import numpy as np

from hetero_il_ros.core.trust import Trust, assess

COVERAGE = ("covered", "covered_plain", "covered_unwidened")  # the row fields, in that order


def assessed(res, dataset, truth: np.ndarray) -> tuple[Trust, Trust, dict[str, list[bool]]]:
    """The verdict, the verdict with plain percentiles, and the COVERAGE fields of a row."""
    verdict = assess(res, dataset)
    plain = assess(res, dataset, expanded=False)
    unwidened = assess(res, dataset, widen=False)
    held = [((t.low <= truth) & (truth <= t.high)).tolist() for t in (verdict, plain, unwidened)]
    return verdict, plain, dict(zip(COVERAGE, held, strict=True))
