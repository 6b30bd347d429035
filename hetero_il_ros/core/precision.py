"""The arithmetic of f's training steps: float32, or bfloat16 matrix products where the CPU has them.

Training f is matrix products of minibatches through 256 x 256 layers, and on a CPU with native
bfloat16 units (Intel AMX or AVX512-BF16) those run about 3x faster in bfloat16: Stage 2's 200
updates of f per iteration took 1.1 s instead of 3.4 s (1024 rows a term, Hopper; with the
relabelling, 1.8 s instead of 3.1 s in bench/stage2_cost.py), and Stage 1's default fit of
`bags/default_fleet` 23.3-31.0 s instead of 37.1-47.3 s with two workers (two runs), to the same α̂
(bench/stage1_speed.py --precisions float32 bfloat16). Only the forward and backward passes of
the training steps change: under `training_precision` the linear layers compute in bfloat16 with
float32 accumulation, the weights, the optimiser's state and everything after the last layer (the
transition layer, the Gaussian likelihoods, every loss) stay float32, and scoring, the E-steps and
the published scores are float32 always. `auto` picks bfloat16 only where it is native: elsewhere
the conversions are done in software and there is no speed to gain (not measured: the machines
this project runs on have AMX).

No torch at import: the settings read PRECISIONS without it.
"""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Iterator

PRECISIONS = ("auto", "float32", "bfloat16")


@functools.cache
def native_bfloat16() -> bool:
    """Whether this CPU multiplies bfloat16 matrices in hardware (AMX tiles or AVX512-BF16)."""
    import torch

    probes = ("_is_amx_tile_supported", "_is_avx512_bf16_supported")
    return any(bool(getattr(torch.cpu, name, lambda: False)()) for name in probes)


def check_precision(precision: str, name: str = "precision") -> str:
    """`precision` if it is one of PRECISIONS, else ValueError naming the setting `name`."""
    if precision not in PRECISIONS:
        raise ValueError(f"{name} must be one of {PRECISIONS}, got {precision!r}")
    return precision


def resolve_precision(precision: str, device: str = "cpu") -> str:
    """`precision` with `auto` decided for `device`: bfloat16 on a CPU with native bfloat16, else float32.

    On a GPU `auto` is float32: its float32 training is not what limits this project's runs."""
    if check_precision(precision) != "auto":
        return precision
    return "bfloat16" if device == "cpu" and native_bfloat16() else "float32"


@contextlib.contextmanager
def training_precision(precision: str, device: str = "cpu") -> Iterator[None]:
    """The forward pass of a training step in `precision` (resolved); its backward follows it by itself."""
    import torch

    resolved = resolve_precision(precision, device)
    device_type = torch.device(device).type
    with torch.autocast(device_type, dtype=torch.bfloat16, enabled=resolved == "bfloat16"):
        yield
