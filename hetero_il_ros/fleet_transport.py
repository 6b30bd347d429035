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
from hetero_il_ros.core.samples import Samples


@dataclass(frozen=True, kw_only=True)
class Chunk(Samples):
    """Consecutive samples of one demonstrator (every per-row field the recording had) with where
    they belong: the demonstrator's sample index they start at, and on the last chunk the total."""

    source_id: str
    demonstrator_id: str
    bag_path: str
    chunk_index: int
    first_index: int
    crc32: int
    last: bool
    total_samples: int  # on the last chunk; 0 elsewhere


def payload_crc(states: np.ndarray, actions: np.ndarray) -> int:
    return zlib.crc32(
        np.ascontiguousarray(actions, np.float32).tobytes(),
        zlib.crc32(np.ascontiguousarray(states, np.float32).tobytes()),
    )


def make_chunks(
    source_id: str, demonstrator_id: str, bag_path: str, samples: Samples, chunk_size: int
) -> Iterator[Chunk]:
    """`samples` cut into chunks of at most `chunk_size` (one empty chunk for no samples). The
    receiver orders and pools by episode and step, so a record without them cannot be sent."""
    if samples.episodes is None or samples.steps is None:
        raise ValueError(f"demonstrator {demonstrator_id!r}: samples without episode and step numbers cannot be sent")
    n = len(samples)
    starts = list(range(0, n, chunk_size)) or [0]
    for k, start in enumerate(starts):
        part = Samples.of(**samples.take(slice(start, min(start + chunk_size, n))).record())
        last = k == len(starts) - 1
        yield Chunk(
            **part.record(),
            source_id=source_id,
            demonstrator_id=demonstrator_id,
            bag_path=bag_path,
            chunk_index=k,
            first_index=start,
            crc32=payload_crc(part.states, part.actions),
            last=last,
            total_samples=n if last else 0,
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

    def samples(self, demonstrator_id: str) -> Samples:
        """The demonstrator's chunks joined in sample order."""
        return Samples.concat(self._ordered(demonstrator_id))

    def dataset(self, ids: Sequence[str] | None = None) -> FleetDataset:
        """These demonstrators in this order, or every complete one sorted by id (so runs are reproducible)."""
        ids = self.complete() if ids is None else list(ids)
        return FleetDataset.from_samples({d: self.samples(d) for d in ids})

    def checksum(self) -> int:
        """CRC over every complete demonstrator's samples in order: equal fleets, equal checksums."""
        crc = 0
        for d in self.complete():
            crc = zlib.crc32(d.encode(), crc)
            # chunk by chunk, all states then all actions: the CRC of the joined arrays, without joining them
            for field_name in ("states", "actions"):
                for chunk in self._ordered(d):
                    crc = zlib.crc32(np.ascontiguousarray(getattr(chunk, field_name)).tobytes(), crc)
        return crc
