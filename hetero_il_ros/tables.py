"""Plain-text tables for the terminal and for BENCHMARKS.md."""

from __future__ import annotations

from collections.abc import Sequence


def expertise_table(
    ids: Sequence[str],
    alpha: Sequence[float],
    samples: Sequence[int],
    truth: Sequence[float] | None = None,
) -> str:
    """One row per demonstrator: estimated expertise, the truth and the error where known."""
    head = f"{'demonstrator':<16} {'samples':>8} {'alpha_hat':>9}"
    if truth is not None:
        head += f" {'alpha_true':>10} {'abs_err':>8}"
    rows = [head, "-" * len(head)]
    for i, demo_id in enumerate(ids):
        row = f"{demo_id:<16} {samples[i]:>8d} {alpha[i]:>9.4f}"
        if truth is not None:
            row += f" {truth[i]:>10.4f} {abs(alpha[i] - truth[i]):>8.4f}"
        rows.append(row)
    if truth is not None:
        err = sum(abs(a - t) for a, t in zip(alpha, truth, strict=False)) / len(ids)
        rows.append(f"{'mean abs error':<35} {err:>20.4f}")
    return "\n".join(rows)
