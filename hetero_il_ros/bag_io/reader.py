"""Reading recordings in our schema into arrays, fast, and saying exactly what was wrong.

Fast path: a bag that is one indexed MCAP file is read chunk by chunk without rosbags' message
iterator (`read_indexed_mcap`; other storages go through rosbags). All DemoSample messages of one
demonstrator have the same byte layout (same strings, same dims), so the CDR bytes are decoded as
one numpy matrix instead of message by message — about 3x faster than per-message
deserialisation. When the layouts differ, each message is decoded on its own and the malformed
ones are rejected with a reason.

Damage is reported, never silent: a bag whose index promises more messages than it delivers
(a garbled chunk), or a truncated MCAP file (read back as far as it is intact), comes back with
`problems` filled in; a bag with nothing salvageable raises BagReadError.
"""

from __future__ import annotations

import io
import struct
import zlib
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from rosbags.highlevel import AnyReader

from hetero_il_ros.bag_io.topics import LABEL_TOPIC, SAMPLE_TOPIC
from hetero_il_ros.msg_schemas import DEMO_SAMPLE, OPTIMALITY_LABEL, typestore


class BagReadError(RuntimeError):
    """The recording cannot be used at all; the message says which file and why."""


@dataclass
class DemoRecording:
    path: Path
    demonstrator_id: str
    states: np.ndarray  # (N, state_dim) float32
    actions: np.ndarray  # (N, action_dim) float32
    episodes: np.ndarray  # (N,) uint32
    steps: np.ndarray  # (N,) uint32
    stamps_ns: np.ndarray  # (N,) int64, bag receive time
    rejected: int = 0
    problems: list[str] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.states)


def read_demo_bag(path: str | Path, topic: str = SAMPLE_TOPIC) -> DemoRecording:
    """All DemoSample messages on `topic` of the bag at `path` (a bag folder or a .mcap/.db3 file)."""
    path = Path(path)
    raws, stamps, problems = _raw_messages(path, topic, DEMO_SAMPLE)
    if not raws:
        raise BagReadError(
            f"{path}: topic {topic} has no readable messages" + (f" ({'; '.join(problems)})" if problems else "")
        )
    decoded = _decode_uniform(raws)
    if decoded is None:
        decoded, rejected_reasons = _decode_each(raws)
        if rejected_reasons:
            problems.append(f"{len(rejected_reasons)} malformed samples rejected, first: {rejected_reasons[0]}")
    else:
        rejected_reasons = []
    ids, states, actions, episodes, steps, keep = decoded
    names = Counter(ids)
    demo_id = names.most_common(1)[0][0]
    if len(names) > 1:
        problems.append(f"messages from several demonstrator ids {dict(names)}; using {demo_id!r} for the whole bag")
    return DemoRecording(
        path,
        demo_id,
        states,
        actions,
        episodes,
        steps,
        np.asarray(stamps, np.int64)[keep],
        rejected=len(rejected_reasons),
        problems=problems,
    )


def read_labels(path: str | Path, topic: str = LABEL_TOPIC) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ground truth of a simulated fleet: (episodes, steps, optimal). Evaluation code only."""
    path = Path(path)
    raws, _, problems = _raw_messages(path, topic, OPTIMALITY_LABEL)
    if not raws:
        raise BagReadError(
            f"{path}: no ground-truth labels on {topic}" + (f" ({'; '.join(problems)})" if problems else "")
        )
    store = typestore()
    msgs = [store.deserialize_cdr(r, OPTIMALITY_LABEL) for r in raws]
    return (
        np.array([m.episode for m in msgs], np.uint32),
        np.array([m.step for m in msgs], np.uint32),
        np.array([m.optimal for m in msgs], bool),
    )


def _raw_messages(path: Path, topic: str, msgtype: str) -> tuple[list[bytes], list[int], list[str]]:
    if not path.exists():
        raise BagReadError(f"{path}: no such bag (expected a rosbag2 folder or a .mcap/.db3 file)")
    problems: list[str] = []
    raws: list[bytes] = []
    stamps: list[int] = []
    try:
        with AnyReader([path], default_typestore=typestore()) as reader:
            conns = [c for c in reader.connections if c.topic == topic]
            if not conns:
                topics = sorted({f"{c.topic} ({c.msgtype})" for c in reader.connections})
                raise BagReadError(
                    f"{path}: no topic {topic}; the bag has {', '.join(topics) or 'no topics'}. "
                    "Map the right topic in the ingest parameters"
                )
            wrong = [c.msgtype for c in conns if c.msgtype != msgtype]
            if wrong:
                raise BagReadError(f"{path}: topic {topic} carries {wrong[0]}, expected {msgtype}")
            expected = sum(c.msgcount for c in conns)
            fast = read_indexed_mcap(mcap_file, (topic,)) if (mcap_file := single_mcap(path)) else None
            if fast is not None:
                raws, stamps = fast[topic]
            else:
                for _, stamp, raw in reader.messages(connections=conns):
                    raws.append(bytes(raw))
                    stamps.append(stamp)
            if len(raws) < expected:
                problems.append(
                    f"the bag index lists {expected} messages on {topic} but only {len(raws)} could be "
                    f"read: {expected - len(raws)} lost to a damaged chunk"
                )
    except BagReadError:
        raise
    except Exception as err:  # rosbags/mcap raise many types on damage: report, then salvage
        raws, stamps, how = _salvage_mcap(path, topic)
        problems.append(
            f"unreadable as a whole ({type(err).__name__}: {err}); salvaged {len(raws)} messages from the "
            f"intact part ({how})"
        )
    return raws, stamps, problems


def single_mcap(path: Path) -> Path | None:
    """The bag's storage file when it is one MCAP file (the fast path can take it), else None."""
    if path.is_file():
        return path if path.suffix == ".mcap" else None
    files = [f for f in path.iterdir() if f.name.endswith((".mcap", ".db3")) or ".mcap." in f.name]
    return files[0] if len(files) == 1 and files[0].suffix == ".mcap" else None


def read_indexed_mcap(file: Path, topics: tuple[str, ...]) -> dict[str, tuple[list[bytes], list[int]]] | None:
    """Raw messages of `topics` read straight from the chunks of an indexed MCAP file, per topic in
    log-time order (ties in file order, as rosbags yields them); None when there is no chunk index.

    rosbags yields each message through nested generators and a heap merge, most of the ingest
    node's time; this loop over each decompressed chunk is about 3x faster (bench/ingest_speed.py).
    It also finds messages by the file's own channel ids, where rosbags 0.11.9 matches them to
    metadata.yaml's topic order and reads nothing from some rosbag2-written bags. Damage is treated
    as rosbags treats it (what raises there raises here, so the caller salvages).
    """
    from mcap.reader import make_reader

    with open(file, "rb") as fh:
        try:
            summary = make_reader(fh).get_summary()
        except Exception:  # a damaged summary: rosbags reads what it can of it, as before
            return None
        wanted = {cid: ch.topic for cid, ch in summary.channels.items() if ch.topic in topics} if summary else {}
        if not wanted or not summary.chunk_indexes:  # channels or chunks not in the summary: leave it to rosbags
            return None
        found: dict[str, tuple[list[bytes], list[int]]] = {t: ([], []) for t in topics}
        for index in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
            fh.seek(index.chunk_start_offset)
            records = _chunk_records(fh.read(index.chunk_length), index)
            end, pos = len(records), 0
            first, last = index.message_start_time, index.message_end_time
            while pos < end:
                (length,) = _U64.unpack_from(records, pos + 1)
                stop = pos + 9 + length
                if stop > end:  # a garbled length: an error on a message, else the rest of the chunk is
                    if records[pos] == 0x05:  # skipped (as rosbags does; the count check reports the loss)
                        raise ValueError(f"chunk at {index.chunk_start_offset}: a message overruns the chunk")
                    break
                if records[pos] == 0x05:  # Message: channel u16, sequence u32, log time u64, publish time u64, data
                    if length < 22:
                        raise ValueError(f"chunk at {index.chunk_start_offset}: a message record is too short")
                    channel, _, log_time, _ = _MESSAGE.unpack_from(records, pos + 9)
                    topic = wanted.get(channel)
                    # outside its chunk's time range: garbled (CRC-less chunks), dropped as rosbags does, so
                    # that the count check reports it
                    if topic is not None and first <= log_time <= last:
                        raws, stamps = found[topic]
                        raws.append(records[pos + 31 : stop])
                        stamps.append(log_time)
                pos = stop
    for topic, (raws, stamps) in found.items():
        times = np.asarray(stamps, np.int64)
        if len(times) > 1 and (np.diff(times) < 0).any():
            order = np.argsort(times, kind="stable")
            found[topic] = ([raws[i] for i in order], times[order].tolist())
    return found


_U64 = struct.Struct("<Q")
_MESSAGE = struct.Struct("<HIQQ")


def _chunk_records(chunk: bytes, index) -> bytes:
    """The decompressed, CRC-checked records of one MCAP Chunk record. Sizes and compression come
    from the chunk index, as rosbags takes them (a garbled chunk header is then ignored the same way)."""
    offset, start = index.chunk_start_offset, 49 + len(index.compression)  # fixed fields, then the data
    if len(chunk) < start + index.compressed_size:
        raise ValueError(f"chunk at {offset} is truncated")
    (crc,) = struct.unpack_from("<I", chunk, 33)
    data = chunk[start : start + index.compressed_size]
    if index.compression == "zstd":
        import zstandard

        data = zstandard.ZstdDecompressor().decompress(data, max_output_size=index.uncompressed_size)
    elif index.compression == "lz4":
        import lz4.frame

        data = lz4.frame.decompress(data)
    elif index.compression:
        raise ValueError(f"chunk at {offset}: unsupported compression {index.compression!r}")
    if len(data) != index.uncompressed_size:
        raise ValueError(f"chunk at {offset}: {len(data)} bytes decompressed, the index says {index.uncompressed_size}")
    if crc and zlib.crc32(data) != crc:
        raise ValueError(f"chunk at {offset}: checksum mismatch")
    return data


def _salvage_mcap(path: Path, topic: str) -> tuple[list[bytes], list[int], str]:
    """Every intact chunk of a damaged MCAP: through its index when the summary survived (a bad
    chunk costs only its own messages), else front to back up to the damage (a truncated file)."""
    from mcap.exceptions import EndOfFile
    from mcap.reader import NonSeekingReader, make_reader
    from mcap.records import Message
    from mcap.stream_reader import StreamReader

    files = [path] if path.is_file() else sorted(path.glob("*.mcap"))
    raws: list[bytes] = []
    stamps: list[int] = []
    bad_chunks, how = 0, "by chunk index"
    for f in files:
        with open(f, "rb") as fh:
            try:
                summary = make_reader(fh).get_summary()
            except Exception:
                summary = None
            if summary is None or not summary.chunk_indexes:
                how = "front to back, up to the damage"
                fh.seek(0)
                try:
                    for _, channel, message in NonSeekingReader(fh).iter_messages(log_time_order=False):
                        if channel.topic == topic:
                            raws.append(message.data)
                            stamps.append(message.log_time)
                except Exception:  # the damaged tail: what came before it is kept
                    pass
                continue
            wanted = {cid for cid, ch in summary.channels.items() if ch.topic == topic}
            for index in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
                fh.seek(index.chunk_start_offset)
                found: list[tuple[bytes, int]] = []
                try:
                    for record in StreamReader(io.BytesIO(fh.read(index.chunk_length)), skip_magic=True).records:
                        if isinstance(record, Message) and record.channel_id in wanted:
                            found.append((record.data, record.log_time))
                except EndOfFile:
                    pass
                except Exception:  # this chunk is garbled: skip it whole, its partial content is suspect
                    bad_chunks += 1
                    continue
                raws += [d for d, _ in found]
                stamps += [t for _, t in found]
    note = f"read {how}" + (f", {bad_chunks} damaged chunk(s) skipped" if bad_chunks else "")
    return raws, stamps, note


def _cdr_layout(raw: bytes) -> tuple[int, ...] | None:
    """Byte offsets of the DemoSample fields in one CDR message (little endian, 4-byte aligned)."""
    if raw[:2] != b"\x00\x01":
        return None
    pos = 4 + 8  # encapsulation header, stamp (sec, nanosec)

    def string_end(p: int) -> int:
        (n,) = struct.unpack_from("<I", raw, p)
        return (p + 4 + n + 3) & ~3 if p + 4 + n <= len(raw) else -1

    frame_end = string_end(pos)
    if frame_end < 0:
        return None
    id_at = frame_end
    id_end = string_end(id_at)
    if id_end < 0 or id_end + 12 > len(raw):
        return None
    ep_at = id_end
    state_at = ep_at + 8
    (ns,) = struct.unpack_from("<I", raw, state_at)
    action_at = state_at + 4 + 4 * ns
    if action_at + 4 > len(raw):
        return None
    (na,) = struct.unpack_from("<I", raw, action_at)
    if action_at + 4 + 4 * na != len(raw):
        return None
    return pos, id_at, ep_at, state_at, ns, action_at, na


def _decode_uniform(raws: list[bytes]):
    """One numpy pass when every message has the first one's layout; None when they differ."""
    layout = _cdr_layout(raws[0])
    length = len(raws[0])
    if layout is None or any(len(r) != length for r in raws):
        return None
    frame_at, id_at, ep_at, state_at, ns, action_at, na = layout
    buf = np.frombuffer(b"".join(raws), np.uint8).reshape(len(raws), length)

    def u32(col: int) -> np.ndarray:
        return buf[:, col : col + 4].copy().view("<u4").ravel()

    if not (
        (u32(frame_at) == u32(frame_at)[0]).all()
        and (u32(id_at) == u32(id_at)[0]).all()
        and (u32(state_at) == ns).all()
        and (u32(action_at) == na).all()
    ):
        return None
    (id_len,) = struct.unpack_from("<I", raws[0], id_at)
    id_bytes = buf[:, id_at + 4 : id_at + 4 + id_len - 1]
    first_id = id_bytes[0]
    if not (id_bytes == first_id).all():
        return None
    states = buf[:, state_at + 4 : state_at + 4 + 4 * ns].copy().view("<f4")
    actions = buf[:, action_at + 4 : action_at + 4 + 4 * na].copy().view("<f4")
    demo_id = first_id.tobytes().decode()
    return ([demo_id] * len(raws), states, actions, u32(ep_at), u32(ep_at + 4), np.arange(len(raws)))


def _decode_each(raws: list[bytes]):
    """Message by message; samples whose dims differ from the majority are rejected with a reason."""
    store = typestore()
    msgs, reasons, index = [], [], []
    for i, raw in enumerate(raws):
        try:
            msgs.append(store.deserialize_cdr(raw, DEMO_SAMPLE))
            index.append(i)
        except Exception as err:
            reasons.append(f"sample {i}: undecodable ({type(err).__name__})")
    if not msgs:
        return (
            [],
            np.zeros((0, 0), np.float32),
            np.zeros((0, 0), np.float32),
            np.zeros(0, np.uint32),
            np.zeros(0, np.uint32),
            np.zeros(0, int),
        ), reasons
    dims = Counter((len(m.state), len(m.action)) for m in msgs).most_common(1)[0][0]
    good = []
    for i, m in zip(index, msgs, strict=False):
        if (len(m.state), len(m.action)) == dims:
            good.append((i, m))
        else:
            reasons.append(
                f"sample {i} (episode {m.episode} step {m.step}): state/action have "
                f"{len(m.state)}/{len(m.action)} values, the bag's others {dims[0]}/{dims[1]}"
            )
    keep = np.array([i for i, _ in good], int)
    return (
        [m.demonstrator_id for _, m in good],
        np.array([m.state for _, m in good], np.float32).reshape(len(good), dims[0]),
        np.array([m.action for _, m in good], np.float32).reshape(len(good), dims[1]),
        np.array([m.episode for _, m in good], np.uint32),
        np.array([m.step for _, m in good], np.uint32),
        keep,
    ), reasons
