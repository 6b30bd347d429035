"""A fleet on disk: one bag per demonstrator, found from a folder or a YAML manifest.

Layouts accepted:
  - a folder whose sub-folders (or .mcap/.db3 files) are one bag each, named for the demonstrator;
  - a folder with `fleet.yaml`, or the YAML file itself: `demonstrators: {id: bag_path, ...}`
    (relative paths are relative to the manifest).
Ground truth of a simulated fleet is read only by `load_ground_truth`, from the evaluation topic.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from hetero_il_ros.bag_io.reader import BagReadError, DemoRecording, read_demo_bag, read_labels
from hetero_il_ros.core.dataset import FleetDataset, GroundTruth

MANIFEST = "fleet.yaml"


@dataclass
class FleetBags:
    bags: dict[str, Path]  # demonstrator id -> bag path
    root: Path


def find_fleet(location: str | Path) -> FleetBags:
    location = Path(location)
    if not location.exists():
        raise FileNotFoundError(f"fleet {location} does not exist (give a folder of bags or a fleet.yaml manifest)")
    manifest = location if location.is_file() else location / MANIFEST
    if manifest.is_file():
        try:
            doc = yaml.safe_load(manifest.read_text()) or {}
        except yaml.YAMLError as err:
            raise ValueError(f"{manifest}: not valid YAML: {err}") from None
        demos = doc.get("demonstrators")
        if not isinstance(demos, dict) or not demos:
            raise ValueError(f"{manifest}: needs a non-empty mapping 'demonstrators: {{id: bag_path}}'")
        bags = {str(k): (manifest.parent / str(v)) for k, v in demos.items()}
        return FleetBags(bags, manifest.parent)
    if location.suffix.lower() in (".yaml", ".yml"):
        raise FileNotFoundError(f"manifest {location} does not exist")
    bags = {}
    for child in sorted(location.iterdir()):
        if child.name.startswith("."):
            continue
        if child.is_dir() or child.suffix in (".mcap", ".db3"):
            bags[child.stem if child.is_file() else child.name] = child
    if not bags:
        raise FileNotFoundError(
            f"{location}: no bags found (expected one sub-folder or .mcap/.db3 file per demonstrator)"
        )
    return FleetBags(bags, location)


def read_fleet(location: str | Path) -> tuple[dict[str, DemoRecording], dict[str, str]]:
    """Every readable demonstrator's recording, and for each failed one the reason (never raises per bag)."""
    fleet = find_fleet(location)
    recordings: dict[str, DemoRecording] = {}
    failures: dict[str, str] = {}
    for demo_id, bag in fleet.bags.items():
        try:
            recordings[demo_id] = read_demo_bag(bag)
        except BagReadError as err:
            failures[demo_id] = str(err)
    return recordings, failures


def load_fleet(location: str | Path) -> tuple[FleetDataset, dict[str, DemoRecording], dict[str, str]]:
    recordings, failures = read_fleet(location)
    dataset = FleetDataset.from_arrays(
        {k: (r.states, r.actions) for k, r in recordings.items()},
        episodes={k: r.episodes for k, r in recordings.items()},
    )
    return dataset, recordings, failures


def load_ground_truth(location: str | Path, recordings: dict[str, DemoRecording]) -> GroundTruth:
    """Labels from each bag's evaluation topic, matched to the samples by (episode, step)."""
    fleet = find_fleet(location)
    labels = {}
    for demo_id, rec in recordings.items():
        episodes, steps, optimal = read_labels(fleet.bags[demo_id])
        lookup = {(int(e), int(s)): bool(o) for e, s, o in zip(episodes, steps, optimal, strict=False)}
        try:
            labels[demo_id] = [lookup[(int(e), int(s))] for e, s in zip(rec.episodes, rec.steps, strict=False)]
        except KeyError as err:
            raise BagReadError(
                f"{fleet.bags[demo_id]}: sample (episode, step) {err} has no ground-truth label"
            ) from None
    labels = {k: np.asarray(v, bool) for k, v in labels.items()}
    return GroundTruth(labels, {k: float(v.mean()) for k, v in labels.items()})
