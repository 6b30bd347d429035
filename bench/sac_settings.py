"""Which SB3 SAC settings reach a return fastest in wall-clock here: plain SAC on the true reward.

    .venv/bin/python bench/sac_settings.py --env Hopper-v5 --minutes 8 --thresholds 500 1000 2000 \
        --settings default utd_0.5 tf4_gs4 batch_128 batch_512 --out bench/results/sac_settings.json

Each setting trains from scratch for the same wall-clock budget (evaluation time is not counted)
and is evaluated every `--eval-every` seconds of training on 5 deterministic episodes from the
same start states. Settings run one after another in one process with one torch thread, so they
see the same machine; the table reports the training wall time at which each first reached each
threshold, and the best and final returns. One seed per setting: a screen, not a verdict.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import gymnasium as gym
import torch
from run_meta import run_meta
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback

from hetero_il_ros.core.atomic import atomic_write_text
from hetero_il_ros.core.demonstrators import evaluate, policy_from_sb3
from hetero_il_ros.core.stage2 import SACConfig
from hetero_il_ros.core.stage2.trainer import EVAL_SEED

SETTINGS = {  # overrides of core.stage2.SACConfig (SB3's defaults otherwise)
    "default": {},
    "utd_0.5": {"train_freq": 2, "gradient_steps": 1},  # one gradient step per two env steps
    "tf4_gs4": {"train_freq": 4, "gradient_steps": 4},  # same ratio as default, fewer, larger train() calls
    "batch_128": {"batch_size": 128},
    "batch_512": {"batch_size": 512},
}


class _WallClock(BaseCallback):
    """Stops learning after `seconds` of it; evaluates every `every` seconds, off the clock."""

    def __init__(self, env_id: str, seconds: float, every: float, seed: int, log: list[dict]):
        super().__init__()
        self.env_id, self.seconds, self.every, self.seed, self.log = env_id, seconds, every, seed, log
        self.train_s, self.next_eval = 0.0, every

    def _on_training_start(self) -> None:
        self.mark = time.monotonic()

    def _on_step(self) -> bool:
        now = time.monotonic()
        self.train_s += now - self.mark
        if self.train_s >= self.next_eval or self.train_s >= self.seconds:
            returns = evaluate(policy_from_sb3(self.model, {}), self.env_id, 5, seed=EVAL_SEED + self.seed)
            self.log.append({"train_s": self.train_s, "env_steps": self.num_timesteps, "return": float(returns.mean())})
            print(
                f"    {self.train_s:6.0f} s {self.num_timesteps:7d} steps: {returns.mean():.0f}",
                file=sys.stderr,
                flush=True,
            )
            self.next_eval += self.every
        self.mark = time.monotonic()
        return self.train_s < self.seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="Hopper-v5")
    parser.add_argument("--settings", nargs="+", default=list(SETTINGS), choices=list(SETTINGS))
    parser.add_argument("--minutes", type=float, default=8.0, help="training wall-clock per setting")
    parser.add_argument("--eval-every", type=float, default=30.0, help="seconds of training between evaluations")
    parser.add_argument("--thresholds", type=float, nargs="+", default=[500.0, 1000.0, 2000.0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    torch.set_num_threads(1)
    meta = run_meta()
    rows = []
    for name in args.settings:
        print(f"{name}: {SETTINGS[name] or 'SACConfig defaults'}", file=sys.stderr, flush=True)
        kwargs = {**SACConfig().kwargs(), **SETTINGS[name]}
        model = SAC("MlpPolicy", gym.make(args.env), seed=args.seed, device="cpu", verbose=0, **kwargs)
        log: list[dict] = []
        model.learn(10**9, callback=_WallClock(args.env, args.minutes * 60, args.eval_every, args.seed, log))
        rows.append(
            {
                "setting": name,
                "overrides": SETTINGS[name],
                "log": log,
                "env_steps_per_s": log[-1]["env_steps"] / log[-1]["train_s"],
            }
        )
        atomic_write_text(args.out, json.dumps({"meta": meta, "rows": rows}, indent=1))
    print(summarise(rows, args.thresholds))


def summarise(rows: list[dict], thresholds: list[float]) -> str:
    head = " | ".join(f"s to {t:.0f}" for t in thresholds)
    lines = [f"| setting | env steps/s | {head} | best return | final return |", "|---" * (4 + len(thresholds)) + "|"]
    for r in rows:
        reach = []
        for t in thresholds:
            hit = next((e["train_s"] for e in r["log"] if e["return"] >= t), None)
            reach.append("-" if hit is None else f"{hit:.0f}")
        best = max(e["return"] for e in r["log"])
        lines.append(
            f"| {r['setting']} | {r['env_steps_per_s']:.0f} | {' | '.join(reach)} | {best:.0f} | "
            f"{r['log'][-1]['return']:.0f} |"
        )
    return "\n".join(lines)


if __name__ == "__main__":
    main()
