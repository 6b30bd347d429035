"""Train the simulated demonstrators of one MuJoCo task (SAC on the true reward, every snapshot kept).

    .venv/bin/python scripts/train_demonstrators.py Hopper-v5 --steps 200000 --out runs/demonstrators/Hopper-v5

Pick π* and π_sub from the snapshots afterwards with scripts/select_demonstrators.py.
"""

import argparse

from hetero_il_ros.core.demonstrators import train_demonstrator


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("env_id", help="gymnasium MuJoCo task id, e.g. Hopper-v5")
    parser.add_argument("--steps", type=int, default=200_000, help="SAC environment steps")
    parser.add_argument("--eval-every", type=int, default=10_000, help="snapshot + evaluation period in steps")
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--train-freq", type=int, default=1, help="env steps per SAC gradient step (SB3's default 1)")
    parser.add_argument("--gamma", type=float, default=0.99, help="discount (SB3's default 0.99; Swimmer: 0.9999)")
    parser.add_argument("--out", required=True, help="folder for snapshots and log.json")
    args = parser.parse_args()
    train_demonstrator(
        args.env_id,
        args.out,
        args.steps,
        args.eval_every,
        args.eval_episodes,
        args.seed,
        train_freq=args.train_freq,
        gamma=args.gamma,
    )


if __name__ == "__main__":
    main()
