"""The fleet: per-demonstrator (state, action) arrays, validated once on the way in.

Ground-truth optimality labels never live here. They sit in `GroundTruth`, which only the
evaluation code and simulated oracles see, so nothing in the scoring path can read them.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field

import numpy as np

from hetero_il_ros.core.errors import FleetError
from hetero_il_ros.core.samples import Samples


@dataclass(frozen=True, kw_only=True)
class Demonstration(Samples):
    """One demonstrator's accepted samples; `source_index` maps each row to its index on input.

    `episodes` (when the recording has them) says which episode each row belongs to: an
    operator's skill is constant within an episode far more often than between samples, and
    Stage 1 can pool its evidence there. `steps`, each row's step within its episode, says which
    rows follow one another: (s, a, s') transitions for Stage 2's demonstration replay. `stamps_ns`
    (bags only) is each row's bag time, kept for the outputs that put samples back on a timeline.
    """

    demonstrator_id: str
    source_index: np.ndarray
    dropped_nonfinite: int = 0


@dataclass(frozen=True)
class FleetDataset:
    """A validated fleet of at least two demonstrators with one state and one action dimension."""

    demonstrations: tuple[Demonstration, ...]
    state_dim: int
    action_dim: int

    @classmethod
    def from_arrays(
        cls,
        arrays: Mapping[str, tuple[np.ndarray, np.ndarray]],
        min_demonstrators: int = 2,
        episodes: Mapping[str, np.ndarray] | None = None,
        steps: Mapping[str, np.ndarray] | None = None,
    ) -> FleetDataset:
        """`from_samples` for `{demonstrator_id: (states, actions)}` and, optionally, every
        demonstrator's per-row episode numbers (all or none) and, with them, steps within episodes."""
        for name, given in (("episodes", episodes), ("steps", steps)):
            if given is not None and set(given) != set(arrays):
                missing = sorted(set(arrays) ^ set(given))
                raise FleetError(f"{name} must be given for every demonstrator or none; they differ for {missing}")
        if steps is not None and episodes is None:
            raise FleetError("steps number rows within episodes: give episodes with them")
        records = {}
        for demo_id, (states, actions) in arrays.items():
            try:
                records[demo_id] = Samples.of(
                    states,
                    actions,
                    None if episodes is None else episodes[demo_id],
                    None if steps is None else steps[demo_id],
                )
            except FleetError as err:
                raise FleetError(f"demonstrator {demo_id!r}: {err}") from err
        return cls.from_samples(records, min_demonstrators)

    @classmethod
    def from_samples(cls, records: Mapping[str, Samples], min_demonstrators: int = 2) -> FleetDataset:
        """Validate `{demonstrator_id: samples}`; rows with NaN/inf are dropped and counted, and every
        per-row field (episode, step, stamp) goes with its row."""
        if len(records) < min_demonstrators:
            raise FleetError(
                f"a fleet needs at least {min_demonstrators} demonstrators to compare, got {len(records)}"
                f" ({', '.join(map(str, records)) or 'none'}): expertise is only identifiable between operators"
            )
        with_episodes = {k for k, r in records.items() if r.episodes is not None}
        if with_episodes and with_episodes != set(records):
            missing = sorted(set(records) - with_episodes)
            raise FleetError(f"episodes must be given for every demonstrator or none; they differ for {missing}")
        dims: tuple[int, int] | None = None
        first = ""
        demos = []
        for demo_id, record in records.items():
            n = len(record)
            if n == 0:
                raise FleetError(f"demonstrator {demo_id!r} has no samples: remove it or check its recording")
            shape = (record.states.shape[1], record.actions.shape[1])
            if dims is None:
                dims, first = shape, demo_id
            elif shape != dims:
                raise FleetError(
                    f"demonstrator {demo_id!r} has state/action dims {shape[0]}/{shape[1]}, "
                    f"but {first!r} has {dims[0]}/{dims[1]}: all demonstrators must record the same robot"
                )
            finite = np.isfinite(record.states).all(axis=1) & np.isfinite(record.actions).all(axis=1)
            if not finite.any():
                raise FleetError(f"demonstrator {demo_id!r}: all {n} samples contain NaN or inf")
            index = np.flatnonzero(finite)
            kept = Samples.of(**(record if finite.all() else record.take(index)).record())  # no copy when all finite
            demos.append(
                Demonstration(
                    **kept.record(),
                    demonstrator_id=str(demo_id),
                    source_index=index,
                    dropped_nonfinite=int(n - len(index)),
                )
            )
        assert dims is not None
        return cls(tuple(demos), dims[0], dims[1])

    def __iter__(self) -> Iterator[Demonstration]:
        return iter(self.demonstrations)

    def __len__(self) -> int:
        return len(self.demonstrations)

    @property
    def ids(self) -> list[str]:
        return [d.demonstrator_id for d in self.demonstrations]

    @property
    def sizes(self) -> np.ndarray:
        return np.array([len(d) for d in self.demonstrations], dtype=np.int64)

    @property
    def num_samples(self) -> int:
        return int(self.sizes.sum())

    @property
    def has_episodes(self) -> bool:
        return all(d.episodes is not None for d in self.demonstrations)

    @property
    def dropped(self) -> dict[str, int]:
        return {d.demonstrator_id: d.dropped_nonfinite for d in self.demonstrations}

    def index_of(self, demonstrator_id: str) -> int:
        try:
            return self.ids.index(demonstrator_id)
        except ValueError:
            raise KeyError(f"unknown demonstrator {demonstrator_id!r}; the fleet has {self.ids}") from None

    def features(self) -> tuple[np.ndarray, np.ndarray]:
        """All samples as one (N, state_dim + action_dim) float32 matrix and demonstrator indices (N,)."""
        x = np.concatenate([np.concatenate([d.states, d.actions], axis=1) for d in self.demonstrations])
        z = np.repeat(np.arange(len(self), dtype=np.int64), self.sizes)
        return x, z

    def digest(self) -> str:
        """SHA-256 of everything a fit depends on: ids, samples, episodes when recorded (Stage 1 pools
        over them) and steps when recorded (Stage 2's demonstration transitions follow them)."""
        x, z = self.features()
        h = hashlib.sha256(json.dumps(self.ids).encode())
        h.update(np.ascontiguousarray(x).tobytes())
        h.update(np.ascontiguousarray(z).tobytes())
        for name in ("episodes", "steps"):
            per_row = [getattr(d, name) for d in self.demonstrations]
            if all(v is not None for v in per_row):
                h.update(np.concatenate([np.asarray(v, np.int64) for v in per_row]).tobytes())
        return h.hexdigest()

    def split(self, values: np.ndarray) -> list[np.ndarray]:
        """Per-row values in `features()` order, cut into one array per demonstrator."""
        offsets = self.offsets()
        return [values[offsets[i] : offsets[i + 1]] for i in range(len(self))]

    def offsets(self) -> np.ndarray:
        """Row offset of each demonstrator in `features()` (length m + 1)."""
        return np.concatenate([[0], np.cumsum(self.sizes)])


@dataclass(frozen=True)
class GroundTruth:
    """Per-sample optimality labels of a simulated fleet, indexed like the raw input arrays."""

    labels: Mapping[str, np.ndarray]
    alphas: Mapping[str, float] = field(default_factory=dict)

    def aligned(self, dataset: FleetDataset) -> list[np.ndarray]:
        """Labels of the samples the dataset kept, in dataset order."""
        return [np.asarray(self.labels[d.demonstrator_id], bool)[d.source_index] for d in dataset]

    def realised_alphas(self, dataset: FleetDataset) -> np.ndarray:
        """The fraction of optimal samples each demonstrator actually recorded."""
        return np.array([lab.mean() for lab in self.aligned(dataset)])
