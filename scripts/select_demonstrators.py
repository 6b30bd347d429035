"""Choose π* and π_sub from a training run's snapshots, re-evaluate them, and ship them under bags/.

    .venv/bin/python scripts/select_demonstrators.py runs/demonstrators/Hopper-v5 --out bags/policies/Hopper-v5

π*: SAC's return swings between evaluations, so not the last snapshot but the best — and since a
best-of-many on 10 episodes flatters itself, the `--finalists` best by training-time return are
re-evaluated on fresh seeds and the best re-evaluated mean wins. π_sub is the earliest-trained
snapshot whose return lies in the wanted fraction of π*'s (default 10-40%): clearly worse, still
purposeful. The table records the re-evaluated returns.
"""

import argparse
import json
import shutil
from pathlib import Path

from hetero_il_ros.core.atomic import atomic_write_text
from hetero_il_ros.core.demonstrators import DemonstratorPolicy, evaluate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run", type=Path, help="folder written by train_demonstrators.py (log.json + snapshots)")
    parser.add_argument("--out", type=Path, required=True, help="where optimal.safetensors / suboptimal.safetensors go")
    parser.add_argument("--sub-range", type=float, nargs=2, default=(0.10, 0.40), metavar=("LOW", "HIGH"))
    parser.add_argument("--episodes", type=int, default=10, help="re-evaluation episodes per policy")
    parser.add_argument("--finalists", type=int, default=3, help="best snapshots re-evaluated to choose π*")
    args = parser.parse_args()

    log = json.loads((args.run / "log.json").read_text())
    finalists = sorted(log, key=lambda e: -e["return_mean"])[: args.finalists]
    reeval = {}
    for entry in finalists:
        policy = DemonstratorPolicy.load(args.run / f"step_{entry['step']:07d}.safetensors")
        reeval[entry["step"]] = evaluate(policy, entry["env_id"], args.episodes, seed=50_000)
        print(
            f"finalist step {entry['step']:>7}: re-evaluated {reeval[entry['step']].mean():8.1f} ± "
            f"{reeval[entry['step']].std():6.1f}"
        )
    best = max(finalists, key=lambda e: reeval[e["step"]].mean())
    low, high = (f * reeval[best["step"]].mean() for f in args.sub_range)
    candidates = [e for e in log if low <= e["return_mean"] <= high and e["step"] < best["step"]]
    if not candidates:
        raise SystemExit(f"no snapshot with a return in [{low:.0f}, {high:.0f}] before step {best['step']}")
    sub = candidates[0]
    args.out.mkdir(parents=True, exist_ok=True)
    table = {}
    for name, entry in (("optimal", best), ("suboptimal", sub)):
        src = args.run / f"step_{entry['step']:07d}.safetensors"
        policy = DemonstratorPolicy.load(src)
        returns = reeval.get(entry["step"])
        if returns is None:
            returns = evaluate(policy, entry["env_id"], args.episodes, seed=50_000)
        policy.metadata.update(
            selected_as=name,
            reeval_return_mean=float(returns.mean()),
            reeval_return_std=float(returns.std()),
            reeval_episodes=args.episodes,
        )
        policy.save(args.out / f"{name}.safetensors")
        table[name] = policy.metadata
        print(
            f"{name:<10} step {entry['step']:>7}  training-time eval {entry['return_mean']:8.1f}  "
            f"re-evaluated {returns.mean():8.1f} ± {returns.std():6.1f}  ({entry['wall_time_s'] / 60:.0f} min)"
        )
    shutil.copy(args.run / "log.json", args.out / "training_log.json")
    atomic_write_text(args.out / "selection.json", json.dumps(table, indent=2))


if __name__ == "__main__":
    main()
