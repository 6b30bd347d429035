"""Stage 1 cost against fleet size: wall time per epoch and peak memory at 30k, 300k and 1M samples.

    .venv/bin/python bench/stage1_scale.py --sizes 30000 300000 1000000 --epochs 5

Each size runs in its own process (so peak RSS is that size's alone): a synthetic 6-demonstrator
fleet with Hopper's dims (11 + 3), one restart of `--epochs` epochs (E-step every 5), batch 1000,
one torch thread. Memory stays bounded because samples live once in host memory as float32
(N x 14 x 4 bytes), minibatches are gathered from them, and scoring runs in 65k-row batches.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time


def one(size: int, epochs: int) -> dict:
    import numpy as np
    import torch

    from hetero_il_ros.core.em import Stage1Config, fit_stage1
    from hetero_il_ros.core.synthetic import synthetic_fleet

    torch.set_num_threads(1)
    t0 = time.monotonic()
    dataset, _, _ = synthetic_fleet(
        np.linspace(0.1, 0.9, 6), samples=size // 6, state_dim=11, action_dim=3, separation=6.0, seed=0
    )
    build_s = time.monotonic() - t0
    cfg = Stage1Config(model="paper", restarts=1, epochs=epochs, e_step_every=5, lr=1e-3)
    stamps = [time.monotonic()]
    res = fit_stage1(dataset, cfg, progress=lambda _: stamps.append(time.monotonic()))
    epoch_s = np.diff(stamps[1:])  # from the end of epoch 1 on: the first also holds model set-up
    return {
        "samples": dataset.num_samples,
        "epochs": epochs,
        "build_s": build_s,
        "fit_s": res.timing["total_s"],
        "s_per_epoch": float(np.median(epoch_s)),
        "fixed_s": res.timing["total_s"] - float(np.median(epoch_s)) * epochs,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", type=int, nargs="+", default=[30_000, 300_000, 1_000_000])
    parser.add_argument("--epochs", type=int, default=5)
    parser.add_argument("--one", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one:
        print(json.dumps(one(args.one, args.epochs)))
        return
    rows = []
    for size in args.sizes:
        out = subprocess.run(
            [sys.executable, __file__, "--one", str(size), "--epochs", str(args.epochs)],
            check=True,
            capture_output=True,
            text=True,
        ).stdout
        rows.append(json.loads(out.strip().splitlines()[-1]))
        print(rows[-1], file=sys.stderr, flush=True)
    base = rows[0]["s_per_epoch"] / rows[0]["samples"]
    print(
        "| samples | s per epoch (median) | per-sample epoch cost vs smallest | fixed s (split, scoring, E-steps, "
        "held-out test) | peak RSS MB | 5 restarts x 50 epochs (est.) |"
    )
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['samples']:,} | {r['s_per_epoch']:.2f} | {r['s_per_epoch'] / r['samples'] / base:.2f}x | "
            f"{r['fixed_s']:.1f} | {r['peak_rss_mb']:.0f} | {(r['s_per_epoch'] * 50 + r['fixed_s']) * 5 / 60:.1f} min |"
        )


if __name__ == "__main__":
    main()
