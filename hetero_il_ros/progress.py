"""Progress bars of the command line, on stderr, sized for a terminal and for a log file alike.

In a terminal tqdm redraws a bar in place; written to a file or a pipe (CI, `2> fit.log`, a
pipeline's logs) every redraw stays, and a two-minute Stage 1 fit left some 500 of them, one per
epoch and restart. So off a terminal the bar is redrawn at most every LOG_INTERVAL_S seconds, and a
postfix change waits for the next redraw instead of forcing one.
"""

from __future__ import annotations

import math
import sys
from typing import Any

TERMINAL_INTERVAL_S = 0.5
LOG_INTERVAL_S = 15.0


def progress_bar(**kwargs: Any):
    """A tqdm bar on stderr (keyword arguments as tqdm's), redrawn as the module docstring says."""
    from tqdm import tqdm

    interval = TERMINAL_INTERVAL_S if sys.stderr.isatty() else LOG_INTERVAL_S
    return tqdm(file=sys.stderr, mininterval=interval, **kwargs)


def stage1_unit(model: str, unit: int, units: int, dispersion: float) -> dict[str, str]:
    """What a Stage 1 progress line shows of the unit being trained, by name: the model, its unit
    ("k/R" of a consensus model's folds or of an EM's restarts: `auto` trains both side by side), and
    Var(α̂) where the unit has α̂ (folds have none until the shares are fitted, and report NaN)."""
    shown = {"model": model, "fold" if model == "consensus" else "restart": f"{unit + 1}/{units}"}
    if math.isfinite(dispersion):
        shown["var"] = f"{dispersion:.2e}"
    return shown
