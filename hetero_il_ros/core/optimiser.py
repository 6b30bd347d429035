"""The optimiser every model of f (and the mixture's policy network) trains with.

Adam with its multi-tensor update (`foreach`): the same arithmetic as PyTorch's default per-tensor
loop, bit for bit (tests/test_precision.py), in a few fused calls over all parameters instead of a
dozen small ones per parameter tensor. PyTorch picks it by default only for GPU tensors; on a CPU
it took 4 % off a training step of Stage 1's 256 x 256 f on 1000 rows (7.8 to 7.5 ms, one core).
"""

from __future__ import annotations

from collections.abc import Iterable

import torch


def adam(parameters: Iterable[torch.nn.Parameter], lr: float) -> torch.optim.Adam:
    """Adam at learning rate `lr` with PyTorch's other defaults, updating all parameters at once."""
    return torch.optim.Adam(parameters, lr=lr, foreach=True)
