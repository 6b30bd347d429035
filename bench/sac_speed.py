"""How fast can one CPU thread run SAC here: SB3, SB3 with a fused update, the same compiled, and SBX (JAX).

    PYTHONPATH=$SBX_PKGS .venv/bin/python bench/sac_speed.py \
        --out bench/results/issue16/sac_speed.json

SBX is not a project dependency: it is installed beside the venv, with jax/jaxlib/flax/optax and
what they need but no torch or stable-baselines3, by
`.venv/bin/python -m pip install --no-deps --target $SBX_PKGS sbx-rl jax jaxlib flax optax tfp-nightly ...`
(the full list: what `pip install --dry-run --report` of sbx-rl into the venv says is missing); without it on
PYTHONPATH the sbx row is skipped.

Every learner is Hopper-v5 SAC with SB3's defaults where they matter (net_arch [256, 256], batch 256,
lr 3e-4, gamma 0.99, tau 0.005, two critics, learned entropy coefficient), its replay buffer prefilled with
`--prefill` uniformly random transitions. All run in this one process on one thread (torch.set_num_threads(1);
XLA_FLAGS single-threaded Eigen and intra-op pool, set before jax is imported), interleaved round by
round so each sees the same machine load. The process is pinned to one core (`--cpu`): with those flags and
jax's asynchronous dispatch off, XLA still ran SBX's updates on a 2-thread pool of its own beside the Python
thread (top -H: ~190 % CPU). The table reports medians over rounds and ratios to SB3.

Per round and learner:
  train(N)  one `model.train(gradient_steps=N, batch_size=256)` call: SBX runs the N steps as one jitted loop
  train(1)  `model.train(gradient_steps=1, ...)` called K times: the train_freq-1 / gradient_steps-1 regime
  learn     `model.learn(L)` with train_freq 1, gradient_steps 1 on the prefilled buffer: env steps/s

Learners:
  sb3           stable_baselines3.SAC as it is
  sb3_fused     Stage 2's learner (hetero_il_ros.core.stage2.learner.Stage2SAC) without its cloning term:
                SB3's update maths with fused Adam (one kernel per network), the target update as one
                torch._foreach_lerp_, losses read back once per train() call
  sb3_compiled  sb3_fused with its actor pass and both losses under torch.compile (inductor, CPU)
  sbx           sbx.SAC (SB3's API on JAX/flax)
  sb3_fused_redqN  sb3_fused with an ensemble of N critics (SACConfig.n_critics, N = 5 or 10): REDQ's
                target (the min of a random pair) and actor objective (the ensemble's mean)

`--profile-steps` gradient steps of plain SB3 are run under cProfile first and summarised by phase.
`--return-steps S` (0: skipped) then trains each learner from scratch for S env steps with
train_freq 1 / gradient_steps 1 and evaluates 5 deterministic episodes: a one-seed check that the leaner
updates still learn, not a comparison of returns.
"""

from __future__ import annotations

import argparse
import cProfile
import importlib.util
import json
import os
import pstats
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from run_meta import run_meta
from stable_baselines3 import SAC

from hetero_il_ros.core.atomic import atomic_write_text
from hetero_il_ros.core.stage2.learner import Stage2SAC

JAX_ONE_THREAD = {  # read by jax when first imported
    "XLA_FLAGS": "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1",
    # jax otherwise runs each computation on its own 2-thread pool while Python goes on: a second core
    "JAX_CPU_ENABLE_ASYNC_DISPATCH": "false",
}
SAC_KWARGS: dict[str, Any] = {
    "learning_rate": 3e-4,
    "batch_size": 256,
    "gamma": 0.99,
    "tau": 0.005,
    "train_freq": 1,
    "gradient_steps": 1,
    "policy_kwargs": {"net_arch": [256, 256]},
}


class CompiledSAC(Stage2SAC):
    """Stage 2's SAC update with its actor pass and both losses under torch.compile (inductor, CPU)."""

    def _setup_model(self) -> None:
        super()._setup_model()
        self._actor_pass = torch.compile(self._actor_pass)
        self._critic_loss = torch.compile(self._critic_loss)
        self._actor_loss = torch.compile(self._actor_loss)


def make(name: str, env_id: str, seed: int, learning_starts: int) -> Any:
    """A fresh learner `name` on `env_id`; its first `learning_starts` steps are uniformly random."""
    kwargs = {**SAC_KWARGS, "learning_starts": learning_starts, "seed": seed, "verbose": 0}
    if name == "sbx":
        from sbx import SAC as SbxSAC  # jax reads XLA_FLAGS when first imported

        return SbxSAC("MlpPolicy", gym.make(env_id), **kwargs)
    if name == "sb3":
        return SAC("MlpPolicy", gym.make(env_id), device="cpu", **kwargs)
    if name.startswith("sb3_fused_redq"):
        kwargs["policy_kwargs"] = {**kwargs["policy_kwargs"], "n_critics": int(name.removeprefix("sb3_fused_redq"))}
    learner = CompiledSAC if name == "sb3_compiled" else Stage2SAC
    return learner("MlpPolicy", gym.make(env_id), device="cpu", **kwargs)


def timed(fn: Callable[[], Any]) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def train_ones(model: Any, k: int) -> None:
    for _ in range(k):
        model.train(gradient_steps=1, batch_size=model.batch_size)


def speed(names: list[str], args: argparse.Namespace) -> dict[str, dict]:
    """Grad steps/s of train(N), of K train(1) calls, and env steps/s of learn(L), medians over rounds."""
    models, rows = {}, {}
    for name in names:
        setup = time.perf_counter()
        model = make(name, args.env, args.seed, args.prefill)
        model.learn(args.prefill)  # random steps only: fills the buffer, sets up logger and env
        model.train(gradient_steps=args.n, batch_size=model.batch_size)  # jit / compile / allocator warm-up
        train_ones(model, 3)
        model.learn(50, reset_num_timesteps=False)
        models[name] = model
        rows[name] = {"setup_s": time.perf_counter() - setup, "train_n": [], "train_1": [], "learn": []}
        print(f"  {name}: set up in {rows[name]['setup_s']:.1f} s", flush=True)
    for r in range(args.rounds):
        for name, model in models.items():
            row = rows[name]
            row["train_n"].append(args.n / timed(lambda m=model: m.train(gradient_steps=args.n, batch_size=256)))
            row["train_1"].append(args.k / timed(lambda m=model: train_ones(m, args.k)))
            row["learn"].append(args.learn / timed(lambda m=model: m.learn(args.learn, reset_num_timesteps=False)))
            print(
                f"  round {r} {name}: train(N) {row['train_n'][-1]:.0f}/s, train(1) {row['train_1'][-1]:.0f}/s, "
                f"learn {row['learn'][-1]:.0f} env steps/s",
                flush=True,
            )
    for row in rows.values():
        for key in ("train_n", "train_1", "learn"):
            row[f"{key}_median"] = statistics.median(row[key])
    return rows


PHASES = {  # cProfile function names (file fragment, function) → phase
    "replay sampling": [("buffers.py", "sample")],
    "actor forward (sample + log prob, 2 per step)": [("policies.py", "action_log_prob")],
    "critic forwards (critic, target, actor's Q)": [("policies.py", "forward")],
    "backward (entropy, critic, actor losses)": [("_tensor.py", "backward")],
    "Adam steps (3 optimizers)": [("optimizer.py", "wrapper")],
    "zero_grad": [("optimizer.py", "zero_grad")],
    "target polyak update": [("utils.py", "polyak_update")],
    "loss.item() read-backs": [("~", "<method 'item' of 'torch._C.TensorBase' objects>")],
}


def profile_sb3(args: argparse.Namespace) -> dict[str, Any]:
    """cProfile of `--profile-steps` plain SB3 gradient steps, cumulative time by phase."""
    model = make("sb3", args.env, args.seed, args.prefill)
    model.learn(args.prefill)
    model.train(gradient_steps=20, batch_size=256)
    profiler = cProfile.Profile()
    profiler.runcall(model.train, gradient_steps=args.profile_steps, batch_size=256)
    stats = pstats.Stats(profiler).stats  # type: ignore[attr-defined]
    total = next(v[3] for (f, _, fn), v in stats.items() if fn == "train" and f.endswith("sac.py"))
    phases = {}
    for phase, keys in PHASES.items():
        phases[phase] = sum(v[3] for (f, _, fn), v in stats.items() if any(f.endswith(a) and fn == b for a, b in keys))
    phases["rest (Python in train, F.mse_loss, torch.cat/min, logger)"] = total - sum(phases.values())
    print(f"  profile of {args.profile_steps} SB3 SAC gradient steps: {1e3 * total / args.profile_steps:.2f} ms each")
    for phase, seconds in phases.items():
        print(f"    {phase:60s} {1e3 * seconds / args.profile_steps:6.2f} ms  {100 * seconds / total:4.1f} %")
    return {"steps": args.profile_steps, "ms_per_step": 1e3 * total / args.profile_steps, "phases_s": phases}


RETURN_WARMUP = 1000  # random steps before learning in the return check: core.stage2.SACConfig's learning_starts


def returns(names: list[str], args: argparse.Namespace) -> dict[str, dict]:
    """Each learner from scratch for `--return-steps` env steps; mean return of 5 deterministic episodes."""
    out = {}
    for name in names:
        model = make(name, args.env, args.seed, RETURN_WARMUP)
        seconds = timed(lambda m=model: m.learn(args.return_steps))
        env = gym.make(args.env)
        episode_returns = []
        for episode in range(5):
            obs, _ = env.reset(seed=10_000 + episode)
            done, total = False, 0.0
            while not done:
                action, _ = model.predict(obs, deterministic=True)
                obs, reward, terminated, truncated, _ = env.step(action)
                total += float(reward)
                done = terminated or truncated
            episode_returns.append(total)
        out[name] = {"learn_s": seconds, "return_mean": float(np.mean(episode_returns)), "returns": episode_returns}
        print(f"  {name}: {args.return_steps} steps in {seconds:.0f} s, return {out[name]['return_mean']:.0f}")
    return out


NOTES = {
    "sb3": "stable_baselines3.SAC as it is",
    "sb3_fused": "same maths: fused Adam, foreach-lerp target update, one read-back per train()",
    "sb3_compiled": "sb3_fused with sampling and losses under torch.compile",
    "sbx": "sbx.SAC on JAX; train(N) is one jitted loop over N steps",
    "sb3_fused_redq5": "sb3_fused with 5 critics (REDQ's target and actor objective)",
    "sb3_fused_redq10": "sb3_fused with 10 critics (REDQ's target and actor objective)",
}


def table(rows: dict[str, dict], args: argparse.Namespace) -> str:
    base = rows["sb3"]
    lines = [
        f"| learner | grad steps/s train({args.n}) | grad steps/s train(1) | env steps/s learn | "
        "ratio to sb3 (train(N) / train(1) / learn) | notes |",
        "|---|---|---|---|---|---|",
    ]
    for name, row in rows.items():
        ratios = " / ".join(f"{row[k + '_median'] / base[k + '_median']:.2f}" for k in ("train_n", "train_1", "learn"))
        lines.append(
            f"| {name} | {row['train_n_median']:.0f} | {row['train_1_median']:.0f} | {row['learn_median']:.0f} | "
            f"{ratios} | {NOTES[name]} |"
        )
    return "\n".join(lines)


def versions() -> dict[str, str]:
    out = {"gymnasium": gym.__version__}
    if importlib.util.find_spec("sbx") is not None:
        import flax
        import jax
        import optax
        import sbx

        out.update(sbx=sbx.__version__, jax=jax.__version__, flax=flax.__version__, optax=optax.__version__)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="Hopper-v5")
    parser.add_argument("--learners", nargs="+", default=list(NOTES), choices=list(NOTES))
    parser.add_argument("--prefill", type=int, default=5000, help="random transitions in the buffer")
    parser.add_argument("--n", type=int, default=500, help="gradient steps in one train(N) call")
    parser.add_argument("--k", type=int, default=200, help="train(1) calls per round")
    parser.add_argument("--learn", type=int, default=1000, help="env steps of learn() per round")
    parser.add_argument("--rounds", type=int, default=3, help="0: no speed rounds")
    parser.add_argument("--profile-steps", type=int, default=300, help="0: no profile")
    parser.add_argument("--return-steps", type=int, default=0, help="0: no return check")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--cpu", type=int, default=0, help="the one core the whole run is pinned to")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    torch.set_num_threads(1)
    os.environ.update(JAX_ONE_THREAD)
    os.sched_setaffinity(0, {args.cpu})  # what the flags leave (XLA's own 2-thread pool) shares this one core
    names = [n for n in args.learners if n != "sbx" or importlib.util.find_spec("sbx") is not None]
    if "sb3" not in names:
        names.insert(0, "sb3")
    print(f"learners: {names}", flush=True)
    start = time.perf_counter()
    meta = run_meta(jax_env=JAX_ONE_THREAD, **versions(), args=vars(args) | {"out": str(args.out)})
    result: dict[str, Any] = {"meta": meta}
    if args.profile_steps:
        result["profile_sb3"] = profile_sb3(args)
    if args.rounds:
        result["speed"] = speed(names, args)
    if args.return_steps:
        result["returns"] = returns(names, args)
    result["wall_s"] = time.perf_counter() - start
    atomic_write_text(args.out, json.dumps(result, indent=1))
    if args.rounds:
        print(table(result["speed"], args))


if __name__ == "__main__":
    main()
