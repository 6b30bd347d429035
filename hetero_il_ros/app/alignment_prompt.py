"""The alignment question put to a person at a terminal, one sample at a time (alignment_console asks it)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Protocol

import numpy as np


class Sample(Protocol):
    """What is shown of a sample: an AlignmentSample's fields."""

    demonstrator_id: str
    index: int
    score: float
    predicted_optimal: bool
    state: Sequence[float]
    action: Sequence[float]


Ask = Callable[[str], str]
Show = Callable[[str], None]
HELP = (
    "The scorer has learned which samples look optimal, but cannot tell by itself whether it has them\n"
    "upside down. Judge this one sample: is the label it predicts the right one? y: yes, n: no.\n"
    "A majority of 'n' flips every score; a tie or a majority of 'y' keeps them."
)


def vector(values, full: bool = False) -> str:
    """One line (long vectors summarised, 2 decimals), or every value at full precision for '?'."""
    a = np.asarray(values, np.float64)
    if full:
        return np.array2string(a, precision=6, threshold=a.size + 1, max_line_width=100, suppress_small=True)
    return np.array2string(a, precision=2, threshold=16, edgeitems=4, max_line_width=10_000, suppress_small=True)


def describe(i: int, n: int, s: Sample) -> str:
    label = "optimal" if s.predicted_optimal else "not optimal"
    return (
        f"[{i}/{n}] {s.demonstrator_id} sample {s.index}: score {s.score:.3f}, predicted {label}\n"
        f"    state  {vector(s.state)} ({len(s.state)} values)\n"
        f"    action {vector(s.action)} ({len(s.action)} values)"
    )


def ask_sample(i: int, n: int, s: Sample, ask: Ask, show: Show) -> bool:
    """One sample's answer: True if the predicted label is right (EOFError when input ends)."""
    show(describe(i, n, s))
    while True:
        answer = ask("    is this label right? [y/n/?] ").strip().lower()
        if answer in ("y", "yes"):
            return True
        if answer in ("n", "no"):
            return False
        if answer == "?":
            show(f"{HELP}\n    state  {vector(s.state, full=True)}\n    action {vector(s.action, full=True)}")
        else:
            show("    please answer y, n or ?")
