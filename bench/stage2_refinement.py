"""What each term of Eq. 8 does to D_opt's precision: the refinement with terms switched off.

    .venv/bin/python bench/stage2_refinement.py --policies bags/policies/Hopper-v5 --test low --seed 0 \
        --iterations 3 --env-steps 2000

Records a Table 6 fleet (6 x 5000), fits Stage 1 (defaults; the ground truth answers the alignment
queries), then runs the scoring method for a few iterations with the full Eq. 8, without the
mixup term, without the agent-matching penalty, and with the demonstration term alone. After each
iteration it prints f's mean on the truly optimal and the suboptimal demonstrations and the
precision of the relabelled D_opt (top ⌊k·|D|⌋ by f). Stage 1's own top-k precision comes first.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import numpy as np
import torch
from recorded_fleet import load_policies, record_and_fit

from hetero_il_ros.core.stage2 import METHODS, Stage2Trainer
from hetero_il_ros.core.stage2.selection import top_k_indices

VARIANTS = {
    "Eq. 8": {},
    "no mixup": {"mixup_weight": 0.0},
    "no agent penalty": {"agent_weight": 0.0},
    "demonstration term only": {"mixup_weight": 0.0, "agent_weight": 0.0},
    "mixup weight 0.1": {"mixup_weight": 0.1},
    "mixup weight 0.3": {"mixup_weight": 0.3},
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policies", type=Path, required=True)
    parser.add_argument("--test", default="low", choices=["general", "low"])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--iterations", type=int, default=3)
    parser.add_argument("--env-steps", type=int, default=2000)
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS)[:4], choices=list(VARIANTS))
    args = parser.parse_args()
    torch.set_num_threads(1)
    optimal, sub = load_policies(args.policies)
    env_id = optimal.metadata["env_id"]
    fleet = record_and_fit(optimal, sub, args.test, args.seed)
    dataset, truth, fit = fleet.dataset, fleet.truth, fleet.fit
    label = np.concatenate(truth.aligned(dataset))
    print(f"{env_id}, {args.test} test, seed {args.seed}, {args.env_steps} env steps per iteration")
    print("| refinement | iteration | mean f, optimal demos | mean f, suboptimal demos | D_opt precision | return |")
    print("|---|---|---|---|---|---|")
    stage1 = np.concatenate(fit.scores)
    top = top_k_indices(stage1, float(fit.alpha.mean()))
    print(f"| Stage 1 | 0 | {stage1[label].mean():.3f} | {stage1[~label].mean():.3f} | {label[top].mean():.4f} | |")
    for name in args.variants:
        overrides = VARIANTS[name]
        config = dataclasses.replace(METHODS["scoring"], env_steps=args.env_steps, seed=args.seed, **overrides)
        trainer = Stage2Trainer.from_stage1(env_id, dataset, fit, config)
        for _ in range(args.iterations):
            record = trainer.step()
            f = trainer.f.score(trainer.x)
            print(
                f"| {name} | {record.iteration} | {f[label].mean():.3f} | {f[~label].mean():.3f} | "
                f"{label[trainer.positives].mean():.4f} | {record.eval_return:.0f} |",
                flush=True,
            )


if __name__ == "__main__":
    main()
