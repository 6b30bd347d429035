"""The benchmarks' common set-up: the shipped policy pair, and a recorded Table 6 fleet fitted by Stage 1."""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path

from hetero_il_ros.bag_io.fleet import load_fleet, load_ground_truth
from hetero_il_ros.bag_io.reader import DemoRecording
from hetero_il_ros.bag_io.record import record_fleet
from hetero_il_ros.core.alignment import GroundTruthOracle
from hetero_il_ros.core.dataset import FleetDataset, GroundTruth
from hetero_il_ros.core.demonstrators import DemonstratorPolicy
from hetero_il_ros.core.em import Stage1Config, Stage1Result, fit_stage1
from hetero_il_ros.core.fleet_sim import table6_alphas


def load_policies(directory: Path) -> tuple[DemonstratorPolicy, DemonstratorPolicy]:
    """(π*, π_sub) from a bags/policies/<task> directory."""
    return (
        DemonstratorPolicy.load(directory / "optimal.safetensors"),
        DemonstratorPolicy.load(directory / "suboptimal.safetensors"),
    )


@dataclass
class FittedFleet:
    dataset: FleetDataset
    recordings: dict[str, DemoRecording]
    truth: GroundTruth
    fit: Stage1Result


def record_and_fit(
    optimal: DemonstratorPolicy,
    sub: DemonstratorPolicy,
    test: str,
    seed: int,
    demonstrators: int = 6,
    samples: int = 5000,
) -> FittedFleet:
    """Record a Table 6 fleet from one shared π_sub, fit Stage 1 with its defaults; the truth answers the queries."""
    env_id = optimal.metadata["env_id"]
    with tempfile.TemporaryDirectory() as tmp:
        alphas = table6_alphas(demonstrators, test)
        fleet = record_fleet(env_id, optimal, [sub], alphas, samples, Path(tmp) / "fleet", seed=seed)
        dataset, recordings, _ = load_fleet(fleet)
        truth = load_ground_truth(fleet, recordings)
    fit = fit_stage1(dataset, Stage1Config(seed=seed), query=GroundTruthOracle(dataset, truth))
    return FittedFleet(dataset, recordings, truth, fit)
