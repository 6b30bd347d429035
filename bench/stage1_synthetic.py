"""Stage 1 on the synthetic fleets of the test suite (closed-form densities), every E-step side by side.

    .venv/bin/python bench/stage1_synthetic.py --seeds 0 1 2

General: 6 x 1000 samples, levels 0.1-0.9; low: 6 x 5000 samples, levels 0.05-0.15; separation 6.
Settings: lr 1e-3, 2 restarts, 30 (general) / 50 (low) epochs; the held-out test is reported, not
enforced (min_heldout_t = -inf) so that every variant yields an estimate to compare.
"""

import argparse
import dataclasses
import time

import numpy as np
import torch

from hetero_il_ros.core.alignment import GroundTruthOracle
from hetero_il_ros.core.em import Stage1Config, fit_stage1
from hetero_il_ros.core.errors import NotIdentifiableError
from hetero_il_ros.core.fleet_sim import table6_alphas
from hetero_il_ros.core.stage1_config import E_STEPS
from hetero_il_ros.core.synthetic import synthetic_fleet


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--e-steps", nargs="+", default=list(E_STEPS), choices=E_STEPS)
    args = parser.parse_args()
    torch.set_num_threads(1)
    print("| test | E-step | mean abs α error (mean ± std over seeds) | held-out t (mean) | s per fit |")
    print("|---|---|---|---|---|")
    for test, samples, batch, epochs in (("general", 1000, 500, 30), ("low", 5000, 1000, 50)):
        alphas = table6_alphas(6, test)
        fleets = [synthetic_fleet(alphas, samples=samples, separation=6.0, seed=s) for s in args.seeds]
        for mode in args.e_steps:
            errs, ts, secs, refused = [], [], [], 0
            for seed, (ds, truth, _) in zip(args.seeds, fleets, strict=True):
                cfg = Stage1Config(
                    model="paper",
                    lr=1e-3,
                    batch_size=batch,
                    epochs=epochs,
                    restarts=2,
                    e_step=mode,
                    seed=seed,
                    min_heldout_t=-np.inf,
                )
                t0 = time.monotonic()
                try:
                    res = fit_stage1(ds, dataclasses.replace(cfg), query=GroundTruthOracle(ds, truth))
                except NotIdentifiableError:  # every restart collapsed
                    refused += 1
                    continue
                secs.append(time.monotonic() - t0)
                errs.append(np.abs(res.alpha - alphas).mean())
                ts.append(res.restarts[res.selected].heldout_t)
            print(
                f"| {test} | {mode} | {np.mean(errs):.4f} ± {np.std(errs):.4f} | {np.mean(ts):.1f} | "
                f"{np.mean(secs):.1f} |",
                flush=True,
            )


if __name__ == "__main__":
    main()
