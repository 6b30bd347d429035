"""Demonstrations in chunks, ingest -> scorer: splitting, integrity, and reassembly. No ROS import.

Each chunk carries its demonstrator, the index of its first sample, a CRC32 of its payload and,
on the last one, the demonstrator's total, so the receiver can drop duplicates (two ingest nodes,
a re-sent chunk, a late-joiner replay), see gaps, and know when a demonstrator is complete.
"""

from __future__ import annotations

import zlib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field

import numpy as np

from hetero_il_ros.core.dataset import FleetDataset


@dataclass(frozen=True)
class Chunk:
    source_id: str
    demonstrator_id: str
    bag_path: str
    chunk_index: int
    first_index: int
    states: np.ndarray  # (n, state_dim) float32
    actions: np.ndarray  # (n, action_dim) float32
    episodes: np.ndarray  # (n,) uint32
    steps: np.ndarray  # (n,) uint32
    crc32: int
    last: bool
    total_samples: int  # on the last chunk; 0 elsewhere


def payload_crc(states: np.ndarray, actions: np.ndarray) -> int:
    return zlib.crc32(
        np.ascontiguousarray(actions, np.float32).tobytes(),
        zlib.crc32(np.ascontiguousarray(states, np.float32).tobytes()),
    )


def make_chunks(
    source_id: str,
    demonstrator_id: str,
    bag_path: str,
    states: np.ndarray,
    actions: np.ndarray,
    episodes: np.ndarray,
    steps: np.ndarray,
    chunk_size: int,
) -> Iterator[Chunk]:
    n = len(states)
    starts = list(range(0, n, chunk_size)) or [0]
    for k, start in enumerate(starts):
        stop = min(start + chunk_size, n)
        s = np.ascontiguousarray(states[start:stop], np.float32)
        a = np.ascontiguousarray(actions[start:stop], np.float32)
        last = k == len(starts) - 1
        yield Chunk(
            source_id,
            demonstrator_id,
            bag_path,
            k,
            start,
            s,
            a,
            np.asarray(episodes[start:stop], np.uint32),
            np.asarray(steps[start:stop], np.uint32),
            payload_crc(s, a),
            last,
            n if last else 0,
        )


@dataclass
class _Demo:
    state_dim: int
    action_dim: int
    blocks: dict[int, Chunk] = field(default_factory=dict)  # first_index -> chunk
    total: int | None = None
    sources: set[str] = field(default_factory=set)

    def received(self) -> int:
        return sum(len(c.states) for c in self.blocks.values())

    def gaps(self) -> list[tuple[int, int]]:
        out, pos = [], 0
        for first in sorted(self.blocks):
            if first > pos:
                out.append((pos, first))
            pos = max(pos, first + len(self.blocks[first].states))
        if self.total is not None and pos < self.total:
            out.append((pos, self.total))
        return out

    def complete(self) -> bool:
        return self.total is not None and not self.gaps() and self.received() == self.total


class FleetAssembler:
    """Collects chunks from any number of ingest nodes; `add` says what each chunk was."""

    def __init__(self) -> None:
        self._demos: dict[str, _Demo] = {}

    def add(self, chunk: Chunk) -> str:
        """'new', 'duplicate', or a rejection reason starting with 'rejected:' (nothing is stored then)."""
        n = len(chunk.states)
        where = f"chunk {chunk.chunk_index} of {chunk.demonstrator_id!r} from {chunk.source_id!r}"
        if chunk.states.ndim != 2 or chunk.actions.shape[0] != n or len(chunk.episodes) != n or len(chunk.steps) != n:
            return f"rejected: {where}: array lengths disagree"
        if payload_crc(chunk.states, chunk.actions) != chunk.crc32:
            return f"rejected: {where}: CRC mismatch (corrupted in transit)"
        demo = self._demos.get(chunk.demonstrator_id)
        if demo is None:
            demo = self._demos[chunk.demonstrator_id] = _Demo(chunk.states.shape[1], chunk.actions.shape[1])
        if (chunk.states.shape[1], chunk.actions.shape[1]) != (demo.state_dim, demo.action_dim):
            return (
                f"rejected: {where}: dims {chunk.states.shape[1]}/{chunk.actions.shape[1]} differ from "
                f"{demo.state_dim}/{demo.action_dim} received before for this demonstrator"
            )
        known = demo.blocks.get(chunk.first_index)
        if known is not None:
            if known.crc32 == chunk.crc32 and len(known.states) == n:
                return "duplicate"
            return f"rejected: {where}: samples from index {chunk.first_index} already received with other content"
        for first, other in demo.blocks.items():
            if first < chunk.first_index + n and chunk.first_index < first + len(other.states):
                return f"rejected: {where}: overlaps samples {first}..{first + len(other.states) - 1} received before"
        demo.blocks[chunk.first_index] = chunk
        demo.sources.add(chunk.source_id)
        if chunk.last:
            demo.total = chunk.total_samples
        return "new"

    @property
    def demonstrators(self) -> list[str]:
        return sorted(self._demos)

    def complete(self) -> list[str]:
        return [d for d in self.demonstrators if self._demos[d].complete()]

    def incomplete(self) -> dict[str, str]:
        """Per incomplete demonstrator, what is missing."""
        out = {}
        for d in self.demonstrators:
            demo = self._demos[d]
            if not demo.complete():
                total = "unknown (last chunk not seen)" if demo.total is None else str(demo.total)
                out[d] = f"{demo.received()} samples of {total}, gaps {demo.gaps()}"
        return out

    def _ordered(self, demonstrator_id: str) -> list[Chunk]:
        blocks = self._demos[demonstrator_id].blocks
        return [blocks[k] for k in sorted(blocks)]

    def arrays(self, demonstrator_id: str) -> tuple[np.ndarray, np.ndarray]:
        blocks = self._ordered(demonstrator_id)
        return np.concatenate([b.states for b in blocks]), np.concatenate([b.actions for b in blocks])

    def episodes(self, demonstrator_id: str) -> np.ndarray:
        return np.concatenate([b.episodes for b in self._ordered(demonstrator_id)])

    def steps(self, demonstrator_id: str) -> np.ndarray:
        return np.concatenate([b.steps for b in self._ordered(demonstrator_id)])

    def dataset(self, ids: Sequence[str] | None = None) -> FleetDataset:
        """These demonstrators in this order, or every complete one sorted by id (so runs are reproducible)."""
        ids = self.complete() if ids is None else list(ids)
        return FleetDataset.from_arrays(
            {d: self.arrays(d) for d in ids},
            episodes={d: self.episodes(d) for d in ids},
            steps={d: self.steps(d) for d in ids},
        )

    def checksum(self) -> int:
        """CRC over every complete demonstrator's samples in order: equal fleets, equal checksums."""
        crc = 0
        for d in self.complete():
            s, a = self.arrays(d)
            crc = zlib.crc32(d.encode(), crc)
            crc = zlib.crc32(np.ascontiguousarray(s).tobytes(), crc)
            crc = zlib.crc32(np.ascontiguousarray(a).tobytes(), crc)
        return crc
