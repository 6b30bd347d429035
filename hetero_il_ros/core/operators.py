"""Simulated operators who are each bad in their own way, calibrated so that "bad" means bad.

A real fleet's weak operators do not share one suboptimal policy: one is a novice (an early SAC
checkpoint), one is shaky (π* with Gaussian action noise), one is slow (π* acting on the
observation of k steps ago), one is miscalibrated (π* with a constant action offset), one presses
buttons at random. Each of these is only a *suboptimal* operator if its behaviour is clearly worse
than π*: a π* with a tiny bias acts like π* and should be labelled optimal. So every kind but the
checkpoint and the random policy has a strength, and `calibrate` picks the weakest strength on a
ladder whose mean return is at most `max_ratio` (0.5) of π*'s, and tabulates the returns.
"""

from __future__ import annotations

import json
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

OPERATOR_KINDS = ("checkpoint", "noise", "lag", "bias", "random")
CALIBRATION_FILE = "operators.json"  # beside a task's optimal/suboptimal checkpoints (scripts/calibrate_operators.py)
# Strengths tried by `calibrate`, weakest first: noise and bias in units of the action half-range
# (bias along a random unit direction), lag in control steps.
LADDERS: dict[str, tuple[float, ...]] = {
    "noise": (0.2, 0.3, 0.45, 0.6, 0.8, 1.0, 1.5, 2.0),
    "lag": (2, 3, 4, 6, 8, 12, 16),
    "bias": (0.3, 0.45, 0.6, 0.8, 1.0, 1.5, 2.0),
}


class Policy(Protocol):
    def act(self, obs: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray: ...


@dataclass
class BiasedPolicy:
    """π with a constant offset on every action (a miscalibrated operator), clipped to the limits."""

    base: Policy
    bias: np.ndarray
    low: np.ndarray
    high: np.ndarray

    def act(self, obs: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        return np.clip(self.base.act(obs, rng) + self.bias, self.low, self.high)


class NoisyPolicy:
    """π plus Gaussian noise of std `sigma` (per action, absolute units), clipped (a shaky operator).

    The noise comes from the operator's own generator, not the recorder's: it is part of the
    operator's behaviour, present also when policies act by their means.
    """

    def __init__(self, base: Policy, sigma: np.ndarray, low: np.ndarray, high: np.ndarray, seed: int):
        self.base, self.sigma, self.low, self.high = base, sigma, low, high
        self._rng = np.random.default_rng(seed)

    def act(self, obs: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        return np.clip(
            self.base.act(obs, rng) + self.sigma * self._rng.standard_normal(self.sigma.shape), self.low, self.high
        )


class RandomPolicy:
    """Uniform random actions within the limits (an operator pressing buttons at random)."""

    def __init__(self, low: np.ndarray, high: np.ndarray, seed: int):
        self.low, self.high = low, high
        self._rng = np.random.default_rng(seed)

    def act(self, obs: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        return self._rng.uniform(self.low, self.high)


class LaggedPolicy:
    """π acting on the observation from `lag` steps ago (a slow operator); reset every episode."""

    def __init__(self, base: Policy, lag: int):
        self.base, self.lag = base, lag
        self._history: deque[np.ndarray] = deque(maxlen=lag + 1)

    def reset(self) -> None:
        self._history.clear()

    def act(self, obs: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        self._history.append(np.asarray(obs))
        return self.base.act(self._history[0], rng)


def make_operator(kind: str, strength: float, optimal, checkpoint: Policy, seed: int) -> Policy:
    """The suboptimal behaviour of one operator: `kind` of OPERATOR_KINDS at `strength` (see LADDERS)."""
    low, high = optimal.action_low, optimal.action_high
    half_range = (high - low) / 2
    if kind == "checkpoint":
        return checkpoint
    if kind == "random":
        return RandomPolicy(low, high, seed)
    if kind == "noise":
        return NoisyPolicy(optimal, strength * half_range, low, high, seed)
    if kind == "lag":
        return LaggedPolicy(optimal, int(strength))
    if kind == "bias":
        direction = np.random.default_rng(seed).normal(size=optimal.act_dim)
        return BiasedPolicy(optimal, strength * half_range * direction / np.linalg.norm(direction), low, high)
    raise ValueError(f"operator kind must be one of {OPERATOR_KINDS}, got {kind!r}")


def calibrate(
    evaluate: Callable[[Policy], float],
    optimal,
    checkpoint: Policy,
    max_ratio: float = 0.5,
    seed: int = 0,
    kinds: Sequence[str] = OPERATOR_KINDS,
) -> dict:
    """For each kind, the weakest strength whose mean return is at most `max_ratio` x π*'s, with every return tried.

    `evaluate(policy)` is the mean true return over a few fixed-seed episodes. A kind whose whole
    ladder stays above the bar is recorded with `ok: False` and must not be used as suboptimal.
    """
    optimal_return = evaluate(optimal)
    table: dict = {"optimal_return": optimal_return, "max_ratio": max_ratio, "kinds": {}}
    for kind in kinds:
        tried = []
        for strength in LADDERS.get(kind, (0.0,)):
            ret = evaluate(make_operator(kind, strength, optimal, checkpoint, seed))
            tried.append({"strength": strength, "return": ret, "ratio": ret / optimal_return})
            if ret <= max_ratio * optimal_return:
                break
        chosen = tried[-1]
        table["kinds"][kind] = {**chosen, "ok": chosen["ratio"] <= max_ratio, "tried": tried}
    return table


def load_calibration(policies: str | Path) -> dict:
    """The calibration table shipped beside a task's checkpoints; a clear error when it was never made."""
    path = Path(policies) / CALIBRATION_FILE
    if not path.is_file():
        raise FileNotFoundError(
            f"{path} does not exist: per-operator fleets need it (scripts/calibrate_operators.py {policies} makes it)"
        )
    table = json.loads(path.read_text())
    missing = [k for k in OPERATOR_KINDS if k not in table.get("kinds", {})]
    if missing:
        raise ValueError(f"{path}: no calibration for {missing}; rerun scripts/calibrate_operators.py {policies}")
    return table
