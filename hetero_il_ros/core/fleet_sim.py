"""Simulated fleets of demonstrators in MuJoCo, built as the paper's Sec. 4.1 builds them.

Each demonstrator i contributes exactly round(alpha_i · n) (state, action) pairs from rollouts of
π* and the rest from rollouts of its suboptimal policy, whole episodes at a time (the last one cut
to the count), then its episodes are shuffled together. Pairs come from *separate* rollouts, not
from switching policy inside one rollout, because that is what the method assumes (Eq. 3: the
optimal component has π*'s own state distribution, shared by every demonstrator); switching per
step would give each demonstrator its own state distribution. `mode="per_step"` offers the
switching variant for robustness studies, and `mode="lapses"` the realistic one: skill that lapses
inside an episode, a two-state Markov chain per operator (good = π*, bad = its own suboptimal
behaviour) with a mean good-run length of tens of steps.

`mode="drawn"` draws each policy's pairs at random from DRAW_POOL times as many steps of its
rollouts (keeping their episode and step numbers), as the papers this benchmark follows build their
mixtures of pairs. With whole episodes, a demonstrator of a task whose episodes never end early
(HalfCheetah: 1000 steps) holds only five of them, and its small optimal share is part of one.

Real operators are not all bad in the same way, so each demonstrator may have its own suboptimal
behaviour (core/operators.py: an early checkpoint, action noise, a lag, a bias, a random policy),
each calibrated to be clearly worse than π*.

Policies act by their Gaussian's mean by default (`stochastic=False`), as trained policies are
usually run to demonstrate. Sampling instead (`stochastic=True`) spreads an early checkpoint's
actions over π*'s and makes the low-expertise test far harder (measured on Hopper's low test:
α error 0.02 deterministic against 0.25 stochastic).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from hetero_il_ros.core.operators import OPERATOR_KINDS, Policy, make_operator
from hetero_il_ros.core.samples import Samples

MIXTURES = ("separate", "drawn", "per_step", "lapses")
SUBOPTIMAL = ("shared", "per-operator")
DRAW_POOL = 10  # mode "drawn": pairs are drawn from this many times their number of rollout steps
LAPSE_LENGTH = 20.0  # mode "lapses": mean length in steps of a run of good (π*) steps


@dataclass(frozen=True, kw_only=True)
class Trajectories(Samples):
    """Samples of one demonstrator in recording order (episodes and steps set; stamps come when
    they are written to a bag), with ground truth kept beside them."""

    optimal: np.ndarray  # ground truth: produced by π*
    returns: list[float]  # true return of every complete episode collected


def rollouts(env, policy: Policy, n: int, rng: np.random.Generator, stochastic: bool, seed: int) -> list[dict]:
    """Whole episodes of `policy` until n steps are collected (the last one cut to fit)."""
    episodes, total, k = [], 0, 0
    while total < n:
        if hasattr(policy, "reset"):
            policy.reset()
        obs, _ = env.reset(seed=seed + k)
        states, actions, ret, done = [], [], 0.0, False
        while not done and total + len(states) < n:
            action = policy.act(obs, rng if stochastic else None)
            states.append(obs)
            actions.append(action)
            obs, reward, terminated, truncated, _ = env.step(action)
            ret += float(reward)
            done = terminated or truncated
        episodes.append(
            {
                "states": np.array(states),
                "actions": np.array(actions),
                "steps": np.arange(len(states), dtype=np.uint32),
                "return": ret,
                "complete": done,
            }
        )
        total += len(states)
        k += 1
    return episodes


def draw(episodes: list[dict], n: int, rng: np.random.Generator) -> list[dict]:
    """n of the episodes' steps drawn uniformly without replacement, each episode keeping its drawn steps in order."""
    sizes = [len(e["states"]) for e in episodes]
    picked = np.zeros(sum(sizes), bool)
    picked[rng.choice(len(picked), size=n, replace=False)] = True
    out = []
    for e, keep in zip(episodes, np.split(picked, np.cumsum(sizes)[:-1]), strict=True):
        if keep.any():
            out.append({**e, "states": e["states"][keep], "actions": e["actions"][keep], "steps": e["steps"][keep]})
    return out


def mixture_demonstrator(
    env,
    optimal: Policy,
    suboptimal: Policy,
    alpha: float,
    n: int,
    rng: np.random.Generator,
    seed: int,
    stochastic: bool = False,
    mode: str = "separate",
    lapse_length: float = LAPSE_LENGTH,
) -> Trajectories:
    """One demonstrator with expertise alpha and n samples (see the module docstring).

    `lapse_length` (mode "lapses" only): the mean number of steps of a run of good steps.
    """
    if mode in ("separate", "drawn"):
        n_opt, drawn = round(alpha * n), mode == "drawn"
        eps = []
        sources = ((optimal, n_opt, True, seed), (suboptimal, n - n_opt, False, seed + 100_000))
        for policy, count, opt, policy_seed in sources:
            if count:
                episodes = rollouts(env, policy, DRAW_POOL * count if drawn else count, rng, stochastic, policy_seed)
                eps += [(e, opt) for e in (draw(episodes, count, rng) if drawn else episodes)]
        order = rng.permutation(len(eps))
        parts = [eps[i] for i in order]
        return Trajectories(
            states=np.concatenate([e["states"] for e, _ in parts]).astype(np.float32),
            actions=np.concatenate([e["actions"] for e, _ in parts]).astype(np.float32),
            episodes=np.concatenate([np.full(len(e["states"]), k, np.uint32) for k, (e, _) in enumerate(parts)]),
            steps=np.concatenate([e["steps"] for e, _ in parts]),
            optimal=np.concatenate([np.full(len(e["states"]), opt) for e, opt in parts]),
            returns=[e["return"] for e, _ in parts if e["complete"]],
        )
    if mode == "per_step":  # exactly round(alpha n) steps use π*, at random positions of one long recording
        use_opt = np.zeros(n, bool)
        use_opt[: round(alpha * n)] = True
        rng.shuffle(use_opt)
    elif mode == "lapses":
        use_opt = lapse_schedule(n, alpha, lapse_length, rng)
    else:
        raise ValueError(f"mode must be one of {MIXTURES}, got {mode!r}")
    return switching_rollout(env, optimal, suboptimal, use_opt, rng, seed, stochastic)


def lapse_schedule(n: int, alpha: float, good_run: float, rng: np.random.Generator) -> np.ndarray:
    """n steps of a two-state Markov chain (True = good): stationary P(good) = alpha, mean good run `good_run` steps.

    Leaving the good state has probability 1/good_run per step; entering it, alpha / (good_run (1 - alpha)),
    so bad runs last good_run (1 - alpha) / alpha steps on average. The chain starts from its
    stationary law; the realised fraction of good steps (the truth) scatters around alpha.
    """
    if not 0.0 < alpha < 1.0:
        return np.full(n, alpha >= 1.0)
    if good_run < 1.0:
        raise ValueError(f"the mean good-run length must be at least 1 step, got {good_run}")
    leave = 1.0 / good_run
    enter = min(1.0, alpha * leave / (1.0 - alpha))
    u = rng.random(n)
    out = np.empty(n, bool)
    state = bool(u[0] < alpha)
    for t in range(n):
        out[t] = state
        state = (u[t] >= leave) if state else (u[t] < enter)
    return out


def switching_rollout(
    env, optimal: Policy, suboptimal: Policy, use_opt: np.ndarray, rng: np.random.Generator, seed: int, stochastic: bool
) -> Trajectories:
    """One long recording of len(use_opt) steps, acting with π* where use_opt is True, episodes back to back."""
    states, actions, episodes, steps, returns = [], [], [], [], []
    k, t = 0, 0
    obs, _ = env.reset(seed=seed)
    ret = 0.0
    for i in range(len(use_opt)):
        for p in (optimal, suboptimal):
            if t == 0 and hasattr(p, "reset"):
                p.reset()
        policy = optimal if use_opt[i] else suboptimal
        action = policy.act(obs, rng if stochastic else None)
        states.append(obs), actions.append(action), episodes.append(k), steps.append(t)
        obs, reward, terminated, truncated, _ = env.step(action)
        ret += float(reward)
        t += 1
        if terminated or truncated:
            returns.append(ret)
            k, t, ret = k + 1, 0, 0.0
            obs, _ = env.reset(seed=seed + k)
    return Trajectories(
        **Samples.of(states, actions, episodes, steps).record(),
        optimal=np.asarray(use_opt, bool),
        returns=returns,
    )


def table6_alphas(m: int, test: str) -> np.ndarray:
    """The expertise levels of the paper's Table 6: m levels spread evenly over the test's range."""
    low, high = {"general": (0.1, 0.9), "low": (0.05, 0.15)}[test]
    return np.linspace(low, high, m)


def fleet_alphas(spec: str | Sequence[float], m: int = 6) -> np.ndarray:
    if isinstance(spec, str):
        return table6_alphas(m, spec)
    return np.asarray(spec, float)


def suboptimal_policies(
    kind: str, optimal, checkpoint: Policy, m: int, seed: int, calibration: Mapping | None = None
) -> list[Policy]:
    """shared: one early checkpoint for all. per-operator: each operator bad in its own way, the
    kinds of core/operators.py dealt out in a seeded random order (so a kind is not tied to an
    expertise level), each at the strength `calibration` (operators.calibrate) found clearly worse
    than π*; kinds it found not bad enough are left out."""
    kinds = suboptimal_kinds(kind, m, seed, calibration)
    if kind == "shared":
        return [checkpoint]
    return [
        make_operator(k, calibration["kinds"][k]["strength"], optimal, checkpoint, seed * 100 + i)
        for i, k in enumerate(kinds)
    ]


def suboptimal_kinds(kind: str, m: int, seed: int, calibration: Mapping | None = None) -> list[str]:
    """What each policy of `suboptimal_policies(kind, ..., m, seed, calibration)` is, in its order;
    ValueError for an unknown kind or a per-operator fleet without its calibration."""
    if kind == "shared":
        return ["checkpoint"]
    if kind != "per-operator":
        raise ValueError(f"suboptimal kind must be one of {SUBOPTIMAL}, got {kind!r}")
    if calibration is None:
        raise ValueError(
            "per-operator fleets need the task's operator calibration (operators.json beside the policies)"
        )
    return operator_kinds(m, seed, calibration)


def operator_kinds(m: int, seed: int, calibration: Mapping) -> list[str]:
    """The failure kind of each of `m` per-operator demonstrators, in operator order, as
    `suboptimal_policies` deals them."""
    usable = [k for k in OPERATOR_KINDS if calibration["kinds"][k]["ok"]]
    deal = [usable[i % len(usable)] for i in range(m)]
    return [deal[j] for j in np.random.default_rng(seed + 4242).permutation(m)]
