"""The rule core/rival.py replaced, recomputed from a result's record: each contested operator takes
the one fit its answers confirm more often. The record keeps both fits' α̂ and the answers, so the
benchmarks show this rule beside the weighing on the same fits and the same answers."""

from __future__ import annotations

import numpy as np


def one_fit_alpha(res) -> list[float] | None:
    """α̂ had each contested operator taken the one fit its answers confirm more often, a tie keeping the
    fit's own, where core/rival.py weighs the two by those answers: the two rules on the same fits and
    answers. None without a contest."""
    contested = (res.model_choice or {}).get("per_operator") or {}
    if not contested.get("operators"):
        return None
    alpha = res.alpha.tolist()
    own, rival = contested["fits"]
    for demo_id, entry in contested["operators"].items():
        taken = rival if entry[f"{rival}_right"] > entry[f"{own}_right"] else own
        alpha[res.ids.index(demo_id)] = entry[f"{taken}_alpha"]
    return alpha


def one_fit_error(res, truth: np.ndarray) -> dict:
    """The one-fit rule's α̂ and mean abs error for a row; empty without a contest."""
    alpha = one_fit_alpha(res)
    if alpha is None:
        return {}
    return {"alpha_one_fit": alpha, "one_fit_error": float(np.abs(np.array(alpha) - truth).mean())}
