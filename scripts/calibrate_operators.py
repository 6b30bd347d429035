"""Calibrate the per-operator suboptimal behaviours of one task and ship the table beside its policies.

    .venv/bin/python scripts/calibrate_operators.py bags/policies/Hopper-v5

For each kind of core/operators.py the weakest strength whose mean return (deterministic, fixed
seeds) is at most --max-ratio of π*'s is chosen; `operators.json` keeps every return tried, so
the table of returns beside π*'s is the evidence that each "bad" operator is clearly worse.
"""

import argparse
import json
from pathlib import Path

from hetero_il_ros.core.atomic import atomic_write_text
from hetero_il_ros.core.demonstrators import DemonstratorPolicy, evaluate
from hetero_il_ros.core.operators import CALIBRATION_FILE, calibrate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("policies", type=Path, help="folder with optimal.safetensors and suboptimal.safetensors")
    parser.add_argument("--max-ratio", type=float, default=0.5, help="a bad operator's return / π*'s at most")
    parser.add_argument("--episodes", type=int, default=5, help="evaluation episodes per candidate")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    optimal = DemonstratorPolicy.load(args.policies / "optimal.safetensors")
    checkpoint = DemonstratorPolicy.load(args.policies / "suboptimal.safetensors")
    env_id = optimal.metadata["env_id"]

    def mean_return(policy) -> float:
        return float(evaluate(policy, env_id, args.episodes, seed=60_000).mean())

    table = calibrate(mean_return, optimal, checkpoint, args.max_ratio, args.seed)
    table.update(env_id=env_id, episodes=args.episodes, seed=args.seed)
    atomic_write_text(args.policies / CALIBRATION_FILE, json.dumps(table, indent=2))
    print(f"{env_id}: π* {table['optimal_return']:.0f}")
    for kind, row in table["kinds"].items():
        flag = "" if row["ok"] else "  NOT BAD ENOUGH: left out of per-operator fleets"
        print(
            f"  {kind:<10} strength {row['strength']:<5} return {row['return']:8.1f} ({row['ratio']:.2f} of π*){flag}"
        )


if __name__ == "__main__":
    main()
