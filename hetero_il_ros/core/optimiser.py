"""The optimiser every model of f (and the mixture's policy network) trains with.

Adam with its multi-tensor update (`foreach`): the same arithmetic as PyTorch's default per-tensor
loop, bit for bit (tests/test_precision.py), in a few fused calls over all parameters instead of a
dozen small ones per parameter tensor. PyTorch picks it by default only for GPU tensors; on a CPU
the per-tensor loop's Python and dispatch overhead is a noticeable share of a 256 x 256 MLP's
training step at Stage 1's minibatch of 1000 rows (bench/stage1_speed.py).
"""

from __future__ import annotations

from collections.abc import Iterable

import torch


def adam(parameters: Iterable[torch.nn.Parameter], lr: float) -> torch.optim.Adam:
    """Adam at learning rate `lr` with PyTorch's other defaults, updating all parameters at once."""
    return torch.optim.Adam(parameters, lr=lr, foreach=True)
