"""The one sample record: a run of one demonstrator's (state, action) samples, each with its
episode, step and bag stamp.

Every stage of the path hands this record on and adds only its own context around it: a bag read
(`bag_io.reader.DemoRecording`: which file, what was rejected), a transport chunk
(`fleet_transport.Chunk`: where in the demonstrator it starts, its CRC), a fleet member
(`core.dataset.Demonstration`: which input rows were kept), a scored demonstrator
(`curation.ScoredDemonstrator`: scores and α̂) and a simulated rollout (`core.fleet_sim.Trajectories`:
ground truth). Those types subclass `Samples`, so a sample's episode, step and stamp are cut with
`take` and joined with `concat` together with the sample itself, never re-joined by index afterwards.

Per-row fields are optional because not every source has them: arrays handed in by a user have no
episodes, a simulated rollout has no bag stamps until it is written to a bag.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from hetero_il_ros.core.errors import FleetError

PER_ROW = ("episodes", "steps", "stamps_ns")
_DTYPES = {"episodes": np.uint32, "steps": np.uint32, "stamps_ns": np.int64}
_NAMES = {"episodes": "episode numbers", "steps": "step numbers", "stamps_ns": "stamps"}


@dataclass(frozen=True)
class Samples:
    """n samples in recording order; `episodes` and `steps` number them (step within episode),
    `stamps_ns` is each sample's bag receive time. Validated on construction: a record whose
    fields disagree in length cannot exist."""

    states: np.ndarray  # (n, state_dim)
    actions: np.ndarray  # (n, action_dim)
    episodes: np.ndarray | None = None  # (n,) uint32
    steps: np.ndarray | None = None  # (n,) uint32
    stamps_ns: np.ndarray | None = None  # (n,) int64

    def __post_init__(self) -> None:
        if self.states.ndim != 2 or self.actions.ndim != 2:
            raise FleetError(
                f"states and actions must be 2-D (samples x dims), got shapes {self.states.shape} and "
                f"{self.actions.shape}"
            )
        n = self.states.shape[0]
        if self.actions.shape[0] != n:
            raise FleetError(f"{n} states but {self.actions.shape[0]} actions")
        for name in PER_ROW:
            values = getattr(self, name)
            if values is not None and np.shape(values) != (n,):
                raise FleetError(f"{np.shape(values)} {_NAMES[name]} for {n} samples")
        if self.steps is not None and self.episodes is None:
            raise FleetError("steps number samples within episodes: give episodes with them")

    def __len__(self) -> int:
        return int(self.states.shape[0])

    @classmethod
    def of(
        cls,
        states: Any,
        actions: Any,
        episodes: Any = None,
        steps: Any = None,
        stamps_ns: Any = None,
    ) -> Samples:
        """A record from array-likes, converted to the record's dtypes (float32 samples)."""
        per_row = {
            name: None if v is None else np.asarray(v, _DTYPES[name])
            for name, v in zip(PER_ROW, (episodes, steps, stamps_ns), strict=True)
        }
        return Samples(np.asarray(states, np.float32), np.asarray(actions, np.float32), **per_row)

    def record(self) -> dict[str, np.ndarray | None]:
        """The record's own fields, without a subclass's context: `Subclass(**r.record(), ...)`."""
        return {f.name: getattr(self, f.name) for f in fields(Samples)}

    def take(self, rows: np.ndarray | slice) -> Samples:
        """The samples at `rows` (an index array, a mask or a slice), every per-row field with them."""
        return Samples(**{k: None if v is None else np.ascontiguousarray(v[rows]) for k, v in self.record().items()})

    @staticmethod
    def concat(parts: Sequence[Samples]) -> Samples:
        """The parts one after another. A per-row field survives only if every part has it: a run
        where some samples have no stamp has no stamps (a partial column would misplace them)."""
        if not parts:
            raise FleetError("nothing to join: no samples")
        joined = {}
        for name in ("states", "actions", *PER_ROW):
            values = [getattr(p, name) for p in parts]
            joined[name] = None if any(v is None for v in values) else np.concatenate(values)
        if joined["episodes"] is None:
            joined["steps"] = None
        return Samples(**joined)
