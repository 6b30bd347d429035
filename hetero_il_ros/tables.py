"""Plain-text tables for the terminal and for BENCHMARKS.md, and the trust verdict in words."""

from __future__ import annotations

from collections.abc import Sequence


def verdict_word(trusted: bool) -> str:
    return "TRUSTED" if trusted else "UNTRUSTED"


def verdict_line(trusted: bool, reasons: Sequence[str], cautions: Sequence[str] = ()) -> str:
    """The one wording of a trust verdict, for the terminal and logs (the report lists the reasons): a
    line `CAUTION: <caution>` for each caution, then the verdict, last, where scripts read it."""
    verdict = verdict_word(trusted) + ("" if trusted else ": " + "; ".join(reasons))
    return "".join(f"CAUTION: {c}\n" for c in cautions) + verdict


def expertise_table(
    ids: Sequence[str],
    alpha: Sequence[float],
    samples: Sequence[int],
    truth: Sequence[float] | None = None,
    interval: tuple[Sequence[float], Sequence[float], float] | None = None,
) -> str:
    """One row per demonstrator: estimated expertise, its interval (low, high, nominal level) when
    given, and the truth and the error where known."""
    head = f"{'demonstrator':<16} {'samples':>8} {'alpha_hat':>9}"
    if truth is not None:
        head += f" {'alpha_true':>10} {'abs_err':>8}"
    width = len(head)  # the interval goes last: scripts reading columns by position keep working
    if interval is not None:
        head += f" {f'{interval[2]:.0%} interval':>14}"
    rows = [head, "-" * len(head)]
    for i, demo_id in enumerate(ids):
        row = f"{demo_id:<16} {samples[i]:>8d} {alpha[i]:>9.4f}"
        if truth is not None:
            row += f" {truth[i]:>10.4f} {abs(alpha[i] - truth[i]):>8.4f}"
        if interval is not None:
            row += f" {f'{interval[0][i]:.3f}-{interval[1][i]:.3f}':>14}"
        rows.append(row)
    if truth is not None:
        err = sum(abs(a - t) for a, t in zip(alpha, truth, strict=False)) / len(ids)
        rows.append(f"{'mean abs error':<{width - 9}} {err:>8.4f}")
    return "\n".join(rows)
