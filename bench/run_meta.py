"""What every benchmark records about its run, so results say how and where they were made."""

from __future__ import annotations

import os
import platform
import sys
from datetime import date
from pathlib import Path

import stable_baselines3
import torch

from hetero_il_ros.core.precision import resolve_precision


def cpu_model() -> str:
    """The CPU's model name where Linux tells it (machines of one architecture differ: an AVX-512
    Xeon trains f in bfloat16, an AVX2 EPYC in float32), else the architecture."""
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.is_file():
        for line in cpuinfo.read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor() or platform.machine()


def run_meta(**extra) -> dict:
    """The command line, date, machine and library versions, plus the benchmark's own fields."""
    return {
        "command": " ".join(sys.argv),
        "date": date.today().isoformat(),
        "machine": cpu_model(),
        "cores": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "stable_baselines3": stable_baselines3.__version__,
        "auto_precision": resolve_precision("auto"),  # what precision=auto trains f in here (core/precision.py)
        **extra,
    }
