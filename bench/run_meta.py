"""What every benchmark records about its run, so results say how and where they were made."""

from __future__ import annotations

import platform
import sys
from datetime import date

import stable_baselines3
import torch

from hetero_il_ros.core.precision import resolve_precision


def run_meta(**extra) -> dict:
    """The command line, date, machine and library versions, plus the benchmark's own fields."""
    return {
        "command": " ".join(sys.argv),
        "date": date.today().isoformat(),
        "machine": platform.processor() or platform.machine(),
        "torch_threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "stable_baselines3": stable_baselines3.__version__,
        "auto_precision": resolve_precision("auto"),  # what precision=auto trains f in here (core/precision.py)
        **extra,
    }
