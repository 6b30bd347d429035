"""What Stage 2 costs on top of plain SAC, piece by piece, measured interleaved on one fleet.

    .venv/bin/python bench/stage2_cost.py --policies bags/policies/Hopper-v5 \
        --configs scoring scoring+critic_layer_norm=true scoring_rlpd scoring_rlpd_bc \
        --out bench/results/issue16/cost.json

One recorded fleet (Table 6 levels, 6 x 5000) and its Stage 1 fit; then one trainer per config
(a method name, optionally with `+FIELD=VALUE` changes) and plain SAC on the true reward (the
trainer's learner with none of Stage 2's additions, as `bench/stage2.py` runs it), once with
SB3's critics and once with the LayerNorm critics of `critic_layer_norm` (what that choice of
critic costs by itself). After a first
iteration each, every round runs one more iteration of every trainer and `--chunk` env steps of
plain SAC, in turn, so that each sees the same machine load; each round's times are divided by
the plain learners' of the same round, and the table gives the median ratio over rounds with its
range.

An iteration's fixed costs (the f updates, the relabelling of the replay buffer and of the
demonstration transitions) do not grow with its env steps, and its SAC phase does; the cost of a
whole `--iteration-steps` iteration is therefore estimated as
    fixed + sac_s · iteration_steps / chunk   against   plain_s · iteration_steps / chunk,
and reported beside the SAC phase alone. Evaluation is left out of both: every method and plain
SAC evaluate alike.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import sys
import time
from pathlib import Path

import gymnasium as gym
import torch
from overrides import parse_overrides
from recorded_fleet import load_policies, record_and_fit
from run_meta import run_meta

from hetero_il_ros.core.atomic import atomic_write_text
from hetero_il_ros.core.stage2 import METHODS, SACConfig, Stage2Config, Stage2Trainer
from hetero_il_ros.core.stage2.critics import LayerNormSACPolicy
from hetero_il_ros.core.stage2.learner import Stage2SAC

PLAIN = "plain SAC, true reward"
PLAIN_LN = "plain SAC with LayerNorm critics, true reward"


def parse_config(text: str) -> Stage2Config:
    """`name` or `name+FIELD=VALUE+...`: a method with changes."""
    name, *changes = text.split("+")
    if name not in METHODS:
        raise SystemExit(f"{text!r}: {name!r} is not a method; known: {sorted(METHODS)}")
    return dataclasses.replace(METHODS[name], **parse_overrides(changes, Stage2Config))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policies", type=Path, default=Path("bags/policies/Hopper-v5"))
    parser.add_argument("--test", default="general", choices=["general", "low"])
    parser.add_argument("--configs", nargs="+", default=["scoring", "scoring_rlpd", "scoring_rlpd_bc"])
    parser.add_argument("--chunk", type=int, default=1500, help="env steps of each SAC phase in a round")
    parser.add_argument("--iteration-steps", type=int, default=5000, help="env steps of the iteration reported")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    torch.set_num_threads(1)
    configs = {text: parse_config(text) for text in args.configs}  # refused before the fleet is recorded

    optimal, sub = load_policies(args.policies)
    env_id = optimal.metadata["env_id"]
    fleet = record_and_fit(optimal, sub, args.test, args.seed)
    trainers = {}
    for text, config in configs.items():
        config = dataclasses.replace(config, env_steps=args.chunk, seed=args.seed)
        trainers[text] = Stage2Trainer.from_stage1(env_id, fleet.dataset, fleet.fit, config)
        trainers[text].step()  # BC start, warm-up, first f update: not part of an iteration's cost
    sac = SACConfig()
    plains = {}
    for name, policy in ((PLAIN, "MlpPolicy"), (PLAIN_LN, LayerNormSACPolicy)):
        plains[name] = Stage2SAC(policy, gym.make(env_id), seed=args.seed, device="cpu", verbose=0, **sac.kwargs())
        plains[name].learn(sac.learning_starts + args.chunk, progress_bar=False)

    samples: dict[str, list[dict]] = {name: [] for name in [*trainers, *plains]}
    for r in range(args.rounds):
        for name, trainer in trainers.items():
            timing = trainer.step().timing
            fixed = timing["f_s"] + timing["relabel_s"]
            samples[name].append({"sac_s": timing["sac_s"], "fixed_s": fixed})
        for name, model in plains.items():
            t0 = time.monotonic()
            model.learn(args.chunk, reset_num_timesteps=False, progress_bar=False)
            samples[name].append({"sac_s": time.monotonic() - t0, "fixed_s": 0.0})
        print(f"round {r + 1}/{args.rounds} done", file=sys.stderr, flush=True)

    scale = args.iteration_steps / args.chunk
    rows = []
    for name, runs in samples.items():
        iteration = [r["sac_s"] * scale + r["fixed_s"] for r in runs]
        per_round = {  # each round's ratio to the plain learners of the same round: the load is shared
            "sac_phase_ratio": [r["sac_s"] / p["sac_s"] for r, p in zip(runs, samples[PLAIN], strict=True)],
            "iteration_ratio": [t / (p["sac_s"] * scale) for t, p in zip(iteration, samples[PLAIN], strict=True)],
            "iteration_ratio_ln": [t / (p["sac_s"] * scale) for t, p in zip(iteration, samples[PLAIN_LN], strict=True)],
        }
        rows.append(
            {
                "config": name,
                "sac_phase_s": statistics.median(r["sac_s"] for r in runs) * scale,
                "fixed_s": statistics.median(r["fixed_s"] for r in runs),
                **{key: statistics.median(values) for key, values in per_round.items()},
                **{f"{key}_range": [min(values), max(values)] for key, values in per_round.items()},
            }
        )
    meta = run_meta(env_id=env_id, test=args.test, chunk=args.chunk, iteration_steps=args.iteration_steps)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out, json.dumps({"meta": meta, "rows": rows, "samples": samples}, indent=1))
    print(
        f"| config | SAC phase of a {args.iteration_steps}-step iteration | f updates + relabelling | "
        "SAC phase ÷ plain SAC | iteration ÷ plain SAC | iteration ÷ plain SAC with LayerNorm critics |"
    )
    print("|---|---|---|---|---|---|")
    for row in rows:
        ratios = " | ".join(
            f"{row[k]:.2f} ({row[k + '_range'][0]:.2f}–{row[k + '_range'][1]:.2f})"
            for k in ("sac_phase_ratio", "iteration_ratio", "iteration_ratio_ln")
        )
        print(f"| {row['config']} | {row['sac_phase_s']:.1f} s | {row['fixed_s']:.1f} s | {ratios} |")


if __name__ == "__main__":
    main()
