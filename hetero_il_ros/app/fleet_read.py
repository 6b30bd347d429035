"""A recorded fleet read for a command-line job, every problem with it told on stderr first."""

from __future__ import annotations

import argparse
import sys


def read_fleet_for(fleet: str, args: argparse.Namespace):
    """The fleet as `--fleet` and the fleet flags describe it: (dataset, FleetRead, ground truth or None).

    Every skipped bag and every problem is printed first (on stderr, as warnings), so a refusal for
    too few usable demonstrators comes after the reasons."""
    from hetero_il_ros.bag_io.fleet import dataset_of, load_ground_truth, read_fleet
    from hetero_il_ros.bag_io.fleet_options import given_in_args
    from hetero_il_ros.bag_io.reader import BagReadError

    read = read_fleet(fleet, given_in_args(args))
    for skipped in read.skipped:
        print(f"warning: {skipped.line()}", file=sys.stderr)
    for rec in read.recordings.values():
        for problem in rec.problems:
            print(f"warning: {rec.path}: {problem}", file=sys.stderr)
    dataset = dataset_of(read)
    try:
        truth = load_ground_truth(read.fleet, read.recordings)
    except BagReadError:
        truth = None  # a real fleet: no labels
    return dataset, read, truth
