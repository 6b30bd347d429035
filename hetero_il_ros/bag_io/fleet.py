"""Reading a whole fleet, the one way every entry point does it (score, export, report, pipeline, nodes).

`find_fleet` (manifest.py) says which bags are whose and how to read them; here each bag is read
(our DemoSample schema, or generic topics when the fleet names a state topic), a demonstrator's
sessions are joined in the order given (each bag's episodes after the previous bag's), and every
bag that cannot be used is skipped with its reason: a fleet is refused only when fewer than two
demonstrators are left, and then the message lists every skipped bag. Ground truth, when a
simulated or hand-labelled fleet has it, comes from `oracle_labels` or the evaluation topic.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hetero_il_ros.bag_io.bag_source import BagSource
from hetero_il_ros.bag_io.generic import read_bag
from hetero_il_ros.bag_io.labels import load_oracle_labels
from hetero_il_ros.bag_io.manifest import MANIFEST, Fleet, find_fleet
from hetero_il_ros.bag_io.reader import BagReadError, DemoRecording, read_demo_bag, read_labels
from hetero_il_ros.core.dataset import FleetDataset, GroundTruth
from hetero_il_ros.core.errors import FleetError
from hetero_il_ros.core.samples import Samples
from hetero_il_ros.core.screening import screen

__all__ = ["MANIFEST", "FleetRead", "find_fleet", "load_fleet", "load_ground_truth", "read_demonstrator", "read_fleet"]


@dataclass(frozen=True)
class Part:
    """One bag of a demonstrator: its rows [start, stop) of the joined recording, its episode offset."""

    bag: Path
    start: int
    stop: int
    episode_offset: int


@dataclass(frozen=True, kw_only=True)
class FleetRecording(DemoRecording):
    """A demonstrator's bags read as one recording; `parts` says which rows came from which bag."""

    parts: tuple[Part, ...] = ()


@dataclass(frozen=True)
class SkippedBag:
    demonstrator: str
    bag: Path
    reason: str

    def line(self) -> str:
        return f"demonstrator {self.demonstrator!r}: bag {self.bag} skipped: {self.reason}"

    def as_dict(self) -> dict[str, str]:
        return {"demonstrator": self.demonstrator, "bag": str(self.bag), "reason": self.reason}


@dataclass(frozen=True)
class FleetRead:
    fleet: Fleet
    recordings: dict[str, FleetRecording]
    skipped: list[SkippedBag]

    @property
    def failures(self) -> dict[str, str]:
        """Demonstrators with no usable bag at all, and why."""
        out: dict[str, list[str]] = {}
        for s in self.skipped:
            if s.demonstrator not in self.recordings:
                several = len(self.fleet.bags[s.demonstrator]) > 1
                out.setdefault(s.demonstrator, []).append(f"{s.bag}: {s.reason}" if several else s.reason)
        return {k: "; ".join(v) for k, v in out.items()}

    def description(self) -> dict[str, Any]:
        """What a run stores about its input (fleet.json): the bags, the settings, what was skipped."""
        return {
            "fleet": str(self.fleet.manifest or self.fleet.root),
            "demonstrators": {k: [str(b) for b in v] for k, v in self.fleet.bags.items()},
            "used": list(self.recordings),
            "options": self.fleet.options.manifest_entries(),
            "skipped": [s.as_dict() for s in self.skipped],
        }


def read_bag_of(bag: Path, fleet: Fleet, demo_id: str) -> DemoRecording:
    """One bag as the fleet's settings say; BagReadError with a one-line reason when it cannot be used."""
    options = fleet.options
    if options.generic:
        return read_bag(bag, options, demo_id)
    try:
        return read_demo_bag(bag, options.sample_topic)
    except BagReadError as err:
        try:  # a foreign bag: name its topics in one line, whatever rosbags made of the rest
            BagSource(bag).require(options.sample_topic)
        except BagReadError as short:
            raise short from err
        raise BagReadError(" ".join(str(err).split())) from err


def read_demonstrator(fleet: Fleet, demo_id: str) -> tuple[FleetRecording | None, list[SkippedBag]]:
    """One demonstrator's bags joined (None when none is usable), and the bags skipped with their reasons."""
    parts, skipped = [], []
    for bag in fleet.bags[demo_id]:
        try:
            parts.append((bag, read_bag_of(bag, fleet, demo_id)))
        except (BagReadError, ValueError) as err:
            skipped.append(SkippedBag(demo_id, bag, str(err).removeprefix(f"{bag}: ")))
    return (_join(demo_id, parts) if parts else None), skipped


def read_fleet(location: str | Path, given: dict[str, Any] | None = None) -> FleetRead:
    """Every demonstrator with at least one usable bag; never raises for a bad bag (see `skipped`)."""
    fleet = find_fleet(location, given)
    recordings: dict[str, FleetRecording] = {}
    skipped: list[SkippedBag] = []
    for demo_id in fleet.bags:
        rec, bad = read_demonstrator(fleet, demo_id)
        skipped += bad
        if rec is not None:
            recordings[demo_id] = rec
    # readable but not scorable (another robot's dims, nothing finite): skipped the same way
    _, unusable = screen({k: (r.states, r.actions) for k, r in recordings.items()}, min_samples=1)
    for demo_id, reason in unusable.items():
        skipped.append(SkippedBag(demo_id, recordings.pop(demo_id).path, reason))
    return FleetRead(fleet, recordings, skipped)


def _join(demo_id: str, parts: list[tuple[Path, DemoRecording]]) -> FleetRecording:
    """A demonstrator's bags as one recording, each bag's episodes numbered after the previous bag's."""
    offset, start, placed = 0, 0, []
    for bag, rec in parts:
        placed.append(Part(bag, start, start + len(rec), offset))
        start += len(rec)
        offset += int(rec.episodes.max()) + 1 if len(rec) else 0
    recs = [r for _, r in parts]
    renumbered = [
        Samples(**{**r.record(), "episodes": (r.episodes + p.episode_offset).astype(np.uint32)})
        for r, p in zip(recs, placed, strict=True)
    ]
    return FleetRecording(
        **Samples.concat(renumbered).record(),
        path=recs[0].path if len(recs) == 1 else recs[0].path.parent,
        demonstrator_id=demo_id,
        rejected=sum(r.rejected for r in recs),
        problems=[
            f"{p.bag}: {x}" if len(recs) > 1 else x for r, p in zip(recs, placed, strict=True) for x in r.problems
        ],
        parts=tuple(placed),
    )


def dataset_of(read: FleetRead) -> FleetDataset:
    """The fleet's dataset; FleetError listing every skipped bag when fewer than 2 demonstrators are usable."""
    if len(read.recordings) < 2:
        lines = "\n".join(f"  - {s.line()}" for s in read.skipped) or "  (no bag was skipped)"
        raise FleetError(
            f"fleet {read.fleet.manifest or read.fleet.root}: {len(read.recordings)} usable demonstrator(s) "
            f"({', '.join(read.recordings) or 'none'}); a fleet needs at least 2 to compare. Skipped:\n{lines}"
        )
    return FleetDataset.from_samples(read.recordings)


def load_fleet(
    location: str | Path, given: dict[str, Any] | None = None
) -> tuple[FleetDataset, dict[str, FleetRecording], dict[str, str]]:
    """(dataset, recordings, {demonstrator with no usable bag: reason})."""
    read = read_fleet(location, given)
    return dataset_of(read), read.recordings, read.failures


def load_ground_truth(
    location: str | Path | Fleet, recordings: dict[str, DemoRecording], given: dict[str, Any] | None = None
) -> GroundTruth:
    """Labels from the fleet's `oracle_labels` folder, else from each bag's evaluation topic, matched to
    the samples by (episode, step). BagReadError when the fleet has no labels at all."""
    fleet = location if isinstance(location, Fleet) else find_fleet(location, given)
    if fleet.labels_dir is not None:
        return load_oracle_labels(fleet.labels_dir, {k: len(r) for k, r in recordings.items()})
    labels = {}
    for demo_id, rec in recordings.items():
        parts = getattr(rec, "parts", ()) or (Part(rec.path, 0, len(rec), 0),)
        lookup = {}
        for part in parts:
            episodes, steps, optimal = read_labels(part.bag)
            lookup |= {
                (int(e) + part.episode_offset, int(s)): bool(o)
                for e, s, o in zip(episodes, steps, optimal, strict=False)
            }
        try:
            labels[demo_id] = [lookup[(int(e), int(s))] for e, s in zip(rec.episodes, rec.steps, strict=False)]
        except KeyError as err:
            raise BagReadError(f"{rec.path}: sample (episode, step) {err} has no ground-truth label") from None
    labels = {k: np.asarray(v, bool) for k, v in labels.items()}
    return GroundTruth(labels, {k: float(v.mean()) for k, v in labels.items()})
