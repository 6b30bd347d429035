"""Where Stage 1's labelling errors lie within an episode: FN and FP by the sample's step index.

    .venv/bin/python bench/stage1_errors.py --policies bags/policies/Hopper-v5 --test general --seeds 0 1

Records a Table 6 fleet (6 x 5000, the recorder's defaults), fits Stage 1 with the defaults (the
ground truth answering the alignment queries), and splits the optimal and suboptimal samples by
their step within the episode. Under the hard E-step every false negative lowers the optimal
demonstrators' α̂ (the general test's error is almost all FN), so this tells whether the error is
spread over the episode or sits where the two policies' states overlap: the first steps after
reset, which every episode of π* and π_sub shares.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch
from recorded_fleet import load_policies, record_and_fit

BUCKETS = ((0, 10), (10, 30), (30, 100), (100, 300), (300, 1000))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policies", type=Path, required=True)
    parser.add_argument("--test", default="general", choices=["general", "low"])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    args = parser.parse_args()
    torch.set_num_threads(1)
    optimal, sub = load_policies(args.policies)
    env_id = optimal.metadata["env_id"]
    print(f"{env_id}, {args.test} test, 6 x 5000; per seed: samples (errors) by step within the episode")
    print(
        "| seed | mean abs α error | optimal: " + " | ".join(f"steps {a}-{b - 1}" for a, b in BUCKETS) + " | "
        "suboptimal: " + " | ".join(f"steps {a}-{b - 1}" for a, b in BUCKETS) + " |"
    )
    print("|---" * (2 + 2 * len(BUCKETS)) + "|")
    for seed in args.seeds:
        fleet = record_and_fit(optimal, sub, args.test, seed)
        dataset, recordings, truth, fit = fleet.dataset, fleet.recordings, fleet.truth, fleet.fit
        steps = np.concatenate([recordings[d.demonstrator_id].steps[d.source_index] for d in dataset.demonstrations])
        label = np.concatenate(truth.aligned(dataset))
        said = np.concatenate(fit.scores) > 0.5
        cells = []
        for positive in (True, False):
            for lo, hi in BUCKETS:
                here = (label == positive) & (steps >= lo) & (steps < hi)
                cells.append(f"{here.sum()} ({(said[here] != positive).sum()})")
        error = np.abs(fit.alpha - truth.realised_alphas(dataset)).mean()
        print(f"| {seed} | {error:.4f} | " + " | ".join(cells) + " |", flush=True)
        print(
            f"seed {seed}: α̂ - α = {np.round(fit.alpha - truth.realised_alphas(dataset), 4).tolist()}",
            file=sys.stderr,
            flush=True,
        )


if __name__ == "__main__":
    main()
