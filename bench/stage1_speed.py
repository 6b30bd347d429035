"""Stage 1 wall time: restarts (and consensus folds) in turn against side by side, in one run.

    .venv/bin/python bench/stage1_speed.py --fleet bags/default_fleet --models paper auto \
        --out bench/results/stage1_speed.json

Each model is fitted on the same fleet with `workers=1` (in turn, in this process) and with one
worker per core, with the same seed; the two fits must give the same α (they are bit-identical by
construction, and this checks it). Prints one markdown row per (model, workers).
"""

from __future__ import annotations

import argparse
import dataclasses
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
from hetero_il_ros.core.stage1_config import MODELS
from hetero_il_ros.core.workers import default_workers


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--fleet", type=Path, default=Path("bags/default_fleet"))
    parser.add_argument("--models", nargs="+", default=["paper", "auto"], choices=MODELS)
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    torch.set_num_threads(1)
    dataset, _, _ = load_fleet(args.fleet)
    parallel = default_workers(Stage1Config().restarts)
    rows = []
    print("| model | workers | wall s (mean of repeats) | α identical to workers=1 |\n|---|---|---|---|")
    for model in args.models:
        alphas = {}
        for workers in (1, parallel):
            cfg = dataclasses.replace(Stage1Config(model=model, n_queries=0), workers=workers)
            times = []
            for _ in range(args.repeats):
                t0 = time.monotonic()
                res = fit_stage1(dataset, cfg)
                times.append(time.monotonic() - t0)
            alphas[workers] = res.alpha
            same = bool(np.array_equal(alphas[1], res.alpha))
            rows.append(
                {"model": model, "workers": workers, "seconds": times, "alpha": res.alpha.tolist(), "same": same}
            )
            print(f"| {model} | {workers} | {np.mean(times):.1f} | {same} |", flush=True)
    meta = {**run_meta(), "samples": dataset.num_samples, "demonstrators": len(dataset), "cores": os.cpu_count()}
    atomic_write_text(args.out, json.dumps({"meta": meta, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
