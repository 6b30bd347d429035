"""Pseudo-optimal set selection (Algorithm 2, lines 2 and 7-8): pure functions on scores and index sets.

D_opt holds the ⌊k·|D|⌋ samples with the HIGHEST f (the paper's text says "lowest"; its intent,
f -> 1 on optimal samples, needs the highest). Relabelling stops for good once D_opt has changed
by fewer than δ samples for p consecutive iterations (Sec. 3.3.2).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def initial_d_opt(scores: np.ndarray) -> np.ndarray:
    """Algorithm 2, line 2: the indices with f > 0.5, ascending."""
    return np.flatnonzero(np.asarray(scores) > 0.5)


def top_k_indices(scores: np.ndarray, k: float) -> np.ndarray:
    """Indices of the ⌊k·N⌋ highest scores, ascending; ties go to the lower index, so it is deterministic.

    The 1e-9 keeps a product such as 0.29 · 100 = 28.999999999999996 from flooring to 28.
    """
    scores = np.asarray(scores)
    n = int(np.floor(k * len(scores) + 1e-9))
    order = np.argsort(-scores, kind="stable")
    return np.sort(order[:n])


def set_changes(old: np.ndarray, new: np.ndarray) -> int:
    """Δ_t: samples removed plus samples added (the size of the symmetric difference)."""
    return len(np.setxor1d(old, new))


@dataclass(frozen=True)
class RelabelState:
    """Where the early-stop rule stands: consecutive stable iterations, and whether D_opt is frozen."""

    streak: int = 0
    frozen: bool = False


def next_relabel_state(state: RelabelState, changes: int, delta: int, patience: int) -> RelabelState:
    """Count Δ_t < δ in a row; freeze once the count reaches p. Frozen is final."""
    if state.frozen:
        return state
    streak = state.streak + 1 if changes < delta else 0
    return RelabelState(streak, streak >= patience)
