"""The actor Stage 2 hands out: an exponential moving average of the live actor's parameters.

Why: the live actor's return swings from one iteration to the next far more than its learning
moves it. On Hopper one run's deterministic actor went 3243 -> 2871 -> 2492 -> 3236 over four
neighbouring iterations, and behaviour cloning on a fixed D_opt, whose objective does not change,
swung between 522 and 3219. Single Adam steps move a policy across a boundary between staying up
and falling, and the last iteration's actor is whatever the last step left. Averaging the
parameters over the recent updates (Polyak averaging, as the target critics already are) keeps
what the updates agree on; learning itself is untouched, the average only reads the parameters.

The average is updated after every step of the actor's optimiser, so SAC's actor updates and
behaviour cloning's alike, at `rate` per step (horizon about 1 / rate steps: at 1e-3, one
iteration of behaviour cloning's 1000 updates, 0.4 of an iteration of SAC at train_freq 2).
Measured at rate 1e-3, mean of the last 5 of 20 iterations, both read-outs of the same runs:
  - behaviour cloning on D_opt, Hopper low levels, 5 seeds: 0.82 of π*'s return averaged against
    0.66 live, better on every seed; Hopper general levels, 2 seeds: 0.64 against 0.82; Walker2d
    general levels, 1 seed: 0.42 against 0.74;
  - SAC on the learned reward (scoring_rlpd_bc), the same Hopper fleets: 0.92 against 0.94, better
    on one seed, within 0.01 on one and worse on three; Walker2d: 0.62 against 0.82. An actor that has learned to stay
    up stays up, and the average lags it.
So it is off by default (config.Stage2Config.actor_average) and a setting to try per task.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from hetero_il_ros.core.stage2.sac_state import CheckpointError

FILE = "actor_average.safetensors"


class ActorAverage:
    """The running average of `actor`'s parameters, hooked on `actor.optimizer`'s steps."""

    def __init__(self, actor: torch.nn.Module, rate: float):
        if not 0.0 < rate < 1.0:
            raise ValueError(f"the actor average's rate must lie in (0, 1), got {rate}")
        self.rate = rate
        self._live = list(actor.parameters())
        self._names = [n for n, _ in actor.named_parameters()]
        self._average = [p.detach().clone() for p in self._live]
        actor.optimizer.register_step_post_hook(lambda *_: self.update())

    @torch.no_grad()
    def update(self) -> None:
        torch._foreach_lerp_(self._average, [p.detach() for p in self._live], self.rate)

    @contextmanager
    def applied(self) -> Iterator[None]:
        """The actor carries the averaged parameters inside the block, its own again after it."""
        saved = [p.detach().clone() for p in self._live]
        with torch.no_grad():
            torch._foreach_copy_(self._live, self._average)
        try:
            yield
        finally:
            with torch.no_grad():
                torch._foreach_copy_(self._live, saved)

    def save(self, directory: Path) -> None:
        save_file({n: a.contiguous() for n, a in zip(self._names, self._average, strict=True)}, str(directory / FILE))

    def load(self, directory: Path) -> None:
        """The average a checkpoint saved; refused when missing, damaged or of another actor."""
        path = directory / FILE
        try:
            tensors = load_file(str(path))
        except Exception as err:  # safetensors raises its own types on a damaged header; OSError when missing
            raise CheckpointError(f"{path} cannot be read ({type(err).__name__}: {err})") from err
        if sorted(tensors) != sorted(self._names):
            raise CheckpointError(f"{path} holds the average of another actor (parameters {sorted(tensors)})")
        for name, average in zip(self._names, self._average, strict=True):
            found, expected = tuple(tensors[name].shape), tuple(average.shape)
            if found != expected:
                raise CheckpointError(f"{path}: {name} has shape {found}, this run's actor {expected}")
            average.copy_(tensors[name])
