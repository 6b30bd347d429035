"""Stage 1 wall time: restarts (and consensus folds) in turn against side by side, in one run.

    .venv/bin/python bench/stage1_speed.py --fleet bags/default_fleet --models paper auto \
        --precisions float32 bfloat16 --out bench/results/stage1_speed.json

Each model is fitted on the same fleet with `workers=1` (in turn, in this process) and with one
worker per core, with the same seed, in each training precision (core/precision.py); the two
worker counts must give the same α (they are bit-identical by construction, and this checks it),
and the last column says how far each precision's α lies from the first precision's. Prints one
markdown row per (model, precision, workers).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np
import torch
from run_meta import run_meta

from hetero_il_ros.bag_io.fleet import load_fleet
from hetero_il_ros.core.atomic import atomic_write_text
from hetero_il_ros.core.em import Stage1Config, fit_stage1
from hetero_il_ros.core.precision import PRECISIONS, resolve_precision
from hetero_il_ros.core.stage1_config import MODELS
from hetero_il_ros.core.workers import default_workers


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--fleet", type=Path, default=Path("bags/default_fleet"))
    parser.add_argument("--models", nargs="+", default=["paper", "auto"], choices=MODELS)
    parser.add_argument("--precisions", nargs="+", default=["auto"], choices=PRECISIONS)
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    torch.set_num_threads(1)
    dataset, _, _ = load_fleet(args.fleet)
    parallel = default_workers(Stage1Config().restarts)
    rows = []
    print(
        "| model | precision | workers | wall s (mean of repeats) | α identical to workers=1 "
        f"| max abs α difference to {args.precisions[0]} |\n|---|---|---|---|---|---|"
    )
    for model in args.models:
        first = None
        for precision in args.precisions:
            alphas = {}
            for workers in (1, parallel):
                cfg = Stage1Config(model=model, n_queries=0, workers=workers, precision=precision)
                times = []
                for _ in range(args.repeats):
                    t0 = time.monotonic()
                    res = fit_stage1(dataset, cfg)
                    times.append(time.monotonic() - t0)
                alphas[workers] = res.alpha
                first = res.alpha if first is None else first
                same = bool(np.array_equal(alphas[1], res.alpha))
                apart = float(np.abs(res.alpha - first).max())
                rows.append(
                    {
                        "model": model,
                        "precision": resolve_precision(precision),
                        "workers": workers,
                        "seconds": times,
                        "alpha": res.alpha.tolist(),
                        "same": same,
                        "alpha_apart": apart,
                    }
                )
                print(
                    f"| {model} | {resolve_precision(precision)} | {workers} | {np.mean(times):.1f} | {same} "
                    f"| {apart:.1e} |",
                    flush=True,
                )
    meta = {**run_meta(), "samples": dataset.num_samples, "demonstrators": len(dataset), "cores": os.cpu_count()}
    atomic_write_text(args.out, json.dumps({"meta": meta, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
