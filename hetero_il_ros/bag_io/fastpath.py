"""The hand-written fast paths of bag reading, in one place: an MCAP record walk and CDR decoders.

Everything here parses bytes by their published layouts (the MCAP format's records, the CDR of
little-endian ROS 2 messages) instead of going through rosbags or mcap, for two reasons:

- Speed. One topic's messages nearly always share one byte layout (same strings, same dims, same
  joints), so a whole topic is decoded as one numpy matrix instead of message by message, which
  is a few times faster than per-message deserialisation. Every decoder returns None when its
  input is not in the plain layout (another endianness, an odd length, a malformed string) and
  the caller falls back to rosbags, whose results and errors are then the answer.
- Damage. `scan_mcap` streams an MCAP file record by record without its index, so a chunk whose
  CRC fails or that does not decompress costs only its own messages, and a truncated file only
  its incomplete tail; each loss is described by chunk, byte offset and message range.

`tests/test_fastpath.py` checks every decoder against rosbags' deserialiser and the MCAP walk
against the mcap package's reader on every kind of bag the tests write and on bags written by
rosbag2 itself.
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hetero_il_ros.bag_io.fields import JOINT_FIELDS

_U16, _U32, _U64 = struct.Struct("<H"), struct.Struct("<I"), struct.Struct("<Q")
_TIME_AND_LENGTH = struct.Struct("<iII")  # a header stamp (sec, nanosec), then a string length


# -- MCAP --------------------------------------------------------------------------------------------
def single_mcap(path: Path) -> Path | None:
    """The bag's storage file when it is one MCAP file (the fast path can take it), else None."""
    if path.is_file():
        return path if path.suffix == ".mcap" else None
    files = [f for f in path.iterdir() if f.name.endswith((".mcap", ".db3")) or ".mcap." in f.name]
    return files[0] if len(files) == 1 and files[0].suffix == ".mcap" else None


def read_indexed_mcap(file: Path, topics: tuple[str, ...]) -> dict[str, tuple[list[bytes], list[int]]] | None:
    """Raw messages of `topics` from an MCAP file, per topic in log-time order (ties in file order);
    None when the file has no chunks (left to rosbags). Any damage raises ValueError naming the chunk.

    Faster than rosbags' message iterator, and it finds messages by the file's own channel ids,
    where rosbags 0.11.9 matches them to metadata.yaml's topic order and reads nothing from some
    rosbag2-written bags."""
    scan = scan_mcap(file, topics)
    if scan is None or not scan.chunks:
        return None
    if scan.losses:
        raise ValueError(f"{file}: {scan.losses[0].describe()}")
    out = {}
    for topic, (raws, stamps, _) in scan.found.items():
        times = np.asarray(stamps, np.int64)
        order = np.argsort(times, kind="stable")
        out[topic] = ([raws[i] for i in order], times[order].tolist())
    return out


@dataclass
class ChunkLoss:
    """Records the file could not deliver: one damaged chunk, or the truncated tail."""

    chunk: int  # ordinal of the chunk in the file, from 0
    offset: int  # byte offset of its record
    reason: str
    first: dict[str, int] = field(default_factory=dict)  # per topic: index (file order) of its first message lost
    lost: dict[str, int] | None = None  # per topic: how many (None: unknown, everything after `first`)

    def describe(self, topic: str | None = None) -> str:
        where = f"chunk {self.chunk} at byte {self.offset}"
        first = self.first.get(topic, 0) if topic is not None else None
        if self.lost is None:
            tail = "" if topic is None else f"; the {first} samples before it were salvaged, every later one is lost"
            return f"the file is cut inside {where} ({self.reason}){tail}"
        if topic is None:
            return f"damaged {where}: {self.reason}"
        n = self.lost.get(topic, 0)
        lost = f"samples {first}..{first + n - 1} ({n}) lost" if n else "none of its samples lost"
        return f"damaged {where}: {self.reason}; {lost}, the other chunks salvaged"


@dataclass
class McapScan:
    channels: dict[int, tuple[str, str]]  # id -> (topic, message type)
    found: dict[str, tuple[list[bytes], list[int], list[bool]]]  # per topic: data, log time, from a CRC-less chunk
    losses: list[ChunkLoss]
    chunks: int
    data_crc_ok: bool | None  # None: no data section CRC (or the file ends before it)

    def problems(self, path: Path, topic: str, expected: int | None) -> list[str]:
        out = [f"{path}: {loss.describe(topic)}" for loss in self.losses]
        got = len(self.found[topic][0])
        if expected is not None and self.losses:
            out.append(f"{path}: {got} of the {expected} messages metadata.yaml lists on {topic} were salvaged")
        if self.data_crc_ok is False and not self.losses:
            out.append(f"{path}: the data section CRC does not match, though every chunk's did: damage outside them")
        return out


MAGIC = b"\x89MCAP0\r\n"
_MESSAGE = struct.Struct("<HIQQ")  # channel, sequence, log time, publish time
_CHUNK = struct.Struct("<QQQI")  # message start time, end time, uncompressed size, uncompressed CRC
OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK, OP_MESSAGE_INDEX, OP_DATA_END = 2, 3, 4, 5, 6, 7, 0x0F


class _Scanner:
    """The record walk of `scan_mcap`. Messages are kept by channel id and given their topics at the
    end: the mcap writer puts channel records in the first chunk, so when that chunk is damaged
    only the summary section (read last) names the channels of the rest."""

    def __init__(self) -> None:
        self.schemas: dict[int, str] = {}
        self.channels: dict[int, tuple[str, str]] = {}
        self.messages: list[tuple[int, bytes, int, bool]] = []  # channel, data, log time, CRC-less
        self.losses: list[tuple[ChunkLoss, int, dict[int, int] | None]] = []  # loss, messages before, lost per channel

    def records(self, buf: bytes, start: int, end: int, unchecked: bool, span: tuple[int, int] | None) -> list:
        """Schemas and channels of buf[start:end] registered, its messages returned; ValueError on damage."""
        out = []
        while start < end:
            if start + 9 > end:
                raise ValueError("a record header overruns its container")
            op, (length,) = buf[start], _U64.unpack_from(buf, start + 1)
            body, stop = start + 9, start + 9 + length
            if stop > end:
                raise ValueError("a record overruns its container")
            if op == OP_SCHEMA:
                (sid,) = _U16.unpack_from(buf, body)
                self.schemas[sid] = _string(buf, body + 2)[0]
            elif op == OP_CHANNEL:
                cid, sid = struct.unpack_from("<HH", buf, body)
                self.channels[cid] = (_string(buf, body + 4)[0], self.schemas.get(sid, ""))
            elif op == OP_MESSAGE:
                if length < _MESSAGE.size:
                    raise ValueError("a message record is too short")
                cid, _, log_time, _ = _MESSAGE.unpack_from(buf, body)
                if span is not None and not span[0] <= log_time <= span[1]:
                    raise ValueError(f"a message's log time {log_time} lies outside the chunk's range")
                out.append((cid, buf[body + _MESSAGE.size : stop], log_time, unchecked))
            start = stop
        return out

    def lose(self, chunk: int, offset: int, reason: str, per_channel: dict[int, int] | None) -> None:
        self.losses.append((ChunkLoss(chunk, offset, reason), len(self.messages), per_channel))

    def result(self, topics: tuple[str, ...], chunks: int, data_crc_ok: bool | None) -> McapScan:
        found: dict[str, tuple[list[bytes], list[int], list[bool]]] = {t: ([], [], []) for t in topics}
        topic_of = {cid: name for cid, (name, _) in self.channels.items()}
        seen = dict.fromkeys(topics, 0)  # messages delivered or lost so far, per topic
        done = 0
        for loss, before, per_channel in [*self.losses, (None, len(self.messages), None)]:
            for cid, raw, log_time, unchecked in self.messages[done:before]:
                if topic_of.get(cid) in found:
                    raws, stamps, flags = found[topic_of[cid]]
                    raws.append(raw)
                    stamps.append(log_time)
                    flags.append(unchecked)
                    seen[topic_of[cid]] += 1
            done = before
            if loss is None:
                break
            loss.first = dict(seen)
            if per_channel is not None:
                loss.lost = dict.fromkeys(topics, 0)
                for cid, n in per_channel.items():
                    if topic_of.get(cid) in found:
                        loss.lost[topic_of[cid]] += n
                        seen[topic_of[cid]] += n
        return McapScan(self.channels, found, [loss for loss, _, _ in self.losses], chunks, data_crc_ok)


def scan_mcap(file: Path, topics: tuple[str, ...]) -> McapScan | None:
    """Stream through an MCAP file record by record, keeping every intact record; None if not MCAP.

    Needs no index, so a truncated file gives up only its incomplete tail and a damaged chunk (CRC
    mismatch, undecompressible, a record overrunning it, or — without a CRC — a message outside its
    chunk's time range) only its own messages; the message index records that follow a chunk say
    how many of each channel it held. The data section's CRC is checked when present, and the
    summary section is read for the channels."""
    data = file.read_bytes()
    if data[:8] != MAGIC:
        return None
    scan = _Scanner()
    chunks, pos, data_crc_ok, summary = 0, 8, None, False
    lost: dict[int, int] | None = None  # the previous chunk was damaged: its message indexes count what it held
    while pos < len(data):
        if pos + 9 > len(data) or pos + 9 + _U64.unpack_from(data, pos + 1)[0] > len(data):
            if not summary:  # a cut summary costs no data
                scan.lose(chunks, pos, f"it ends at byte {len(data)}", None)
            break
        op, (length,) = data[pos], _U64.unpack_from(data, pos + 1)
        body, stop = pos + 9, pos + 9 + length
        if op == OP_CHUNK:
            lost = None
            try:
                records, crc = _chunk_body(data, body, stop)
                span = None if crc else _CHUNK.unpack_from(data, body)[:2]
                scan.messages += scan.records(records, 0, len(records), not crc, span)
            except Exception as err:  # zstd/lz4 raise their own types: the chunk is lost either way
                lost = {}
                scan.lose(chunks, pos, str(err), lost)
            chunks += 1
        elif op == OP_MESSAGE_INDEX and lost is not None and length >= 6:
            (cid,) = _U16.unpack_from(data, body)
            lost[cid] = lost.get(cid, 0) + _U32.unpack_from(data, body + 2)[0] // 16  # (log time, offset) pairs
        elif op == OP_DATA_END:
            (crc,) = _U32.unpack_from(data, body) if length >= 4 else (0,)
            data_crc_ok = None if not crc else zlib.crc32(data[:pos]) == crc
            summary = True
        elif op == OP_FOOTER:
            break
        elif op in (OP_SCHEMA, OP_CHANNEL, OP_MESSAGE):
            try:
                messages = scan.records(data, pos, stop, True, None)
                scan.messages += [] if summary else messages
            except (ValueError, struct.error, UnicodeDecodeError) as err:
                if not summary:
                    scan.lose(chunks, pos, f"a damaged record outside chunks ({err})", {})
        pos = stop
    return scan.result(topics, chunks, data_crc_ok)


def _string(buf: bytes, pos: int) -> tuple[str, int]:
    (n,) = _U32.unpack_from(buf, pos)
    if pos + 4 + n > len(buf):
        raise ValueError("a string overruns its record")
    return bytes(buf[pos + 4 : pos + 4 + n]).decode(), pos + 4 + n


def _chunk_body(data: bytes, body: int, stop: int) -> tuple[bytes, int]:
    """The decompressed records of the Chunk record whose body spans data[body:stop], and its CRC
    (0: none written), after checking the sizes and, when there is one, the CRC."""
    _, _, size, crc = _CHUNK.unpack_from(data, body)
    compression, at = _string(data, body + _CHUNK.size)
    (compressed,) = _U64.unpack_from(data, at)
    if at + 8 + compressed != stop:
        raise ValueError("the chunk's length fields disagree")
    records = data[at + 8 : stop]
    if compression == "zstd":
        import zstandard

        records = zstandard.ZstdDecompressor().decompress(records, max_output_size=size)
    elif compression == "lz4":
        import lz4.frame

        records = lz4.frame.decompress(records)
    elif compression:
        raise ValueError(f"unsupported compression {compression!r}")
    if len(records) != size:
        raise ValueError(f"{len(records)} bytes decompressed, the chunk header says {size}")
    if crc and zlib.crc32(records) != crc:
        raise ValueError("chunk CRC mismatch")
    return records, crc


# -- DemoSample ---------------------------------------------------------------------------------------
def _demo_sample_layout(raw: bytes) -> tuple[int, ...] | None:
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


def demo_samples(raws: list[bytes]):
    """DemoSample messages as (ids, states, actions, episodes, steps, index of each message), in one
    numpy pass when every message has the first one's layout; None when they differ."""
    layout = _demo_sample_layout(raws[0])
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


# -- JointState ---------------------------------------------------------------------------------------
def joint_states(raws: list[bytes], wanted: tuple[str, ...], fields):
    """JointState messages as (header stamps, rows of the `fields` of the `wanted` joints (all, in the
    first message's order, when none are named), index of the messages used (the others lack a
    wanted joint), the joints used), decoded as one matrix when every message has one byte length
    and one layout; else None."""
    n, length = len(raws), len(raws[0])
    layout = _joint_state_layout(raws[0])
    if layout is None or any(len(r) != length for r in raws):
        return None
    names_at, names_end, names, sequences = layout
    buf = np.frombuffer(b"".join(raws), np.uint8).reshape(n, length)
    fixed = [slice(0, 4), slice(12, names_at + 4)] + [slice(c, c + 4) for c, _, _ in sequences]
    if not all((buf[:, s] == buf[0, s]).all() for s in fixed):  # encapsulation, frame_id, joint and value counts
        return None
    wanted = wanted or tuple(names)
    block = slice(names_at + 4, names_end)
    if (buf[:, block] == buf[0, block]).all():  # the usual robot: one joint order throughout
        index = {name: j for j, name in enumerate(names)}
        if any(w not in index for w in wanted):
            slots = np.full((n, len(wanted)), -1)
        else:
            slots = np.broadcast_to(np.array([index[w] for w in wanted]), (n, len(wanted)))
    else:
        slots = _match_names(buf, names_at + 4, names_end, len(names), wanted)
        if slots is None:
            return None
    chosen = [sequences[JOINT_FIELDS.index(f)] for f in fields]
    if any(count != len(names) for _, _, count in chosen):
        return None  # values not one per joint: message by message, which rejects them
    bad = (slots < 0).any(axis=1)
    good = np.flatnonzero(~bad)
    slots = slots[good]
    rows = [np.take_along_axis(_f8_columns(buf[good], at, count), slots, axis=1) for _, at, count in chosen]
    stamps = _column(buf[good], 4, "<i4").astype(np.int64) * 1_000_000_000 + _column(buf[good], 8, "<u4")
    return stamps, np.hstack(rows), good, wanted


def _match_names(buf: np.ndarray, start: int, end: int, count: int, wanted: tuple[str, ...]) -> np.ndarray | None:
    """For each message (row) and wanted joint, the index of that joint in the message, -1 if absent;
    None when a row's name block does not end where the first row's does (another layout).

    Each name slot is read for all rows at once: its u32 length, then as many bytes as the longest
    wanted name with its NUL, zeroed past the string. Equal length and equal bytes is equal names;
    a hash of the bytes finds the candidate name, and the bytes themselves confirm it."""
    n, length = buf.shape
    encoded = [w.encode() + b"\0" for w in wanted]
    width = (max(map(len, encoded)) + 7) & ~7
    targets = np.zeros((len(wanted), width), np.uint8)
    for j, e in enumerate(encoded):
        targets[j, : len(e)] = np.frombuffer(e, np.uint8)
    sizes = np.array([len(e) for e in encoded], np.int64)
    target_hash = _hash(targets.view("<u8"), sizes)
    by_hash = np.argsort(target_hash)
    sorted_hash = target_hash[by_hash]
    offsets = np.full(n, start, np.int64)
    columns = np.arange(width)
    slots = np.full((n, len(wanted)), -1)
    rows = np.arange(n)
    for s in range(count):  # each name: a u32 length (with its NUL), the bytes, padding to 4
        if (offsets + 4 + width > length).any():  # the window runs past a message: message by message
            return None
        piece = _gather(buf, offsets, 4 + width)
        size = piece[:, :4].copy().view("<u4").ravel().astype(np.int64)
        words = (piece[:, 4:] * (columns < size[:, None])).view("<u8")
        h = _hash(words, size)
        at = np.minimum(np.searchsorted(sorted_hash, h), len(wanted) - 1)
        j = by_hash[at]
        hit = (sorted_hash[at] == h) & (sizes[j] == size) & (words == targets.view("<u8")[j]).all(axis=1)
        slots[rows[hit], j[hit]] = s
        offsets = (offsets + 7 + size) & ~3
    if not (offsets == end).all():
        return None
    return slots


def _hash(words: np.ndarray, sizes: np.ndarray) -> np.ndarray:
    """One uint64 per row of 8-byte words (and the string's size): a multiplicative mix, wrapping."""
    h = sizes.astype(np.uint64)
    with np.errstate(over="ignore"):
        for k in range(words.shape[1]):
            h = (h * np.uint64(0x9E3779B97F4A7C15)) ^ words[:, k]
    return h


def _gather(buf: np.ndarray, offsets: np.ndarray, width: int) -> np.ndarray:
    """`width` bytes from each row of `buf`, starting at that row's offset (a copy; in-row offsets only)."""
    windows = np.lib.stride_tricks.sliding_window_view(buf.ravel(), width)
    return windows[np.arange(len(buf)) * buf.shape[1] + offsets]


def _column(buf: np.ndarray, at: int, dtype: str) -> np.ndarray:
    return buf[:, at : at + 4].copy().view(dtype).ravel()


def _f8_columns(buf: np.ndarray, at: int, count: int) -> np.ndarray:
    return buf[:, at : at + 8 * count].copy().view("<f8").reshape(len(buf), count)


def _joint_state_layout(raw: bytes):
    """(offset of the name count, end of the names, names, [(count offset, data offset, count)] of
    position, velocity, effort) of one plain little-endian JointState; None otherwise."""
    try:
        if raw[:2] != b"\x00\x01":
            return None
        (n,) = _U32.unpack_from(raw, 12)
        if not n or raw[15 + n]:
            return None
        raw[16 : 15 + n].decode()
        names_at = (19 + n) & ~3
        names, pos = strings(raw, names_at)
        if names is None:
            return None
        names_end, sequences = pos, []
        for _ in JOINT_FIELDS:
            count_at = (pos + 3) & ~3
            values, pos = _sequence(raw, pos, 8)
            sequences.append((count_at, pos - 8 * len(values), len(values)))
    except (struct.error, ValueError, IndexError):
        return None
    return (names_at, names_end, names, sequences) if 0 <= len(raw) - pos <= 3 else None


def joint_state(raw: bytes, last: list) -> tuple[int, list[str], tuple[np.ndarray, ...]] | None:
    """(header stamp ns, names, (position, velocity, effort)) of one message, or None for rosbags.

    `last` holds the previous message's name block and names: a robot sends the same names in the
    same order every time, and identical bytes at a 4-aligned offset decode to the same names.
    """
    try:
        if raw[:2] != b"\x00\x01":
            return None
        sec, nanosec, n = _TIME_AND_LENGTH.unpack_from(raw, 4)  # stamp, then the frame_id's length
        if not n or raw[15 + n]:
            return None
        raw[16 : 15 + n].decode()  # frame_id, unused: only checked, as rosbags does
        pos = (19 + n) & ~3
        if last and raw.startswith(last[0], pos):
            names, pos = last[1], pos + len(last[0])
        else:
            names, end = strings(raw, pos)
            if names is None:
                return None
            last[:] = raw[pos:end], names
            pos = end
        position, pos = _sequence(raw, pos, 8)
        velocity, pos = _sequence(raw, pos, 8)
        effort, pos = _sequence(raw, pos, 8)
    except (struct.error, ValueError, IndexError):  # UnicodeDecodeError is a ValueError
        return None
    if not 0 <= len(raw) - pos <= 3:  # rosbags tolerates up to 3 bytes of end padding
        return None
    return sec * 1_000_000_000 + nanosec, names, (position, velocity, effort)


# -- Float32/64MultiArray ----------------------------------------------------------------------------
def multiarrays(raws: list[bytes], item: int) -> np.ndarray | None:
    """`data` of Float32 (`item` 4) or Float64 (8) multi-arrays as one float64 matrix, when every
    message has the first one's layout (same dims, labels, offset and length); else None."""
    layout = _multiarray_layout(raws[0], item)
    length = len(raws[0])
    if layout is None or any(len(r) != length for r in raws):
        return None
    at, count = layout
    buf = np.frombuffer(b"".join(raws), np.uint8).reshape(len(raws), length)
    if not (buf[:, :at] == buf[0, :at]).all():
        return None
    dtype = "<f8" if item == 8 else "<f4"
    return buf[:, at : at + item * count].copy().view(dtype).astype(np.float64).reshape(len(raws), count)


def multiarray(raw: bytes, item: int) -> np.ndarray | None:
    """`data` of one Float32/64 multi-array (the layout skipped); None when it is not in the plain layout."""
    layout = _multiarray_layout(raw, item)
    if layout is None:
        return None
    at, count = layout
    return np.frombuffer(raw, "<f8" if item == 8 else "<f4", count, at)


def _multiarray_layout(raw: bytes, item: int) -> tuple[int, int] | None:
    """(offset, count) of `data` in one plain little-endian multi-array message; None otherwise."""
    try:
        if raw[:2] != b"\x00\x01":
            return None
        (dims,) = _U32.unpack_from(raw, 4)
        pos = 8
        for _ in range(dims):  # MultiArrayDimension: label, size, stride
            labels, pos = strings(raw, pos, 1)
            if labels is None:
                return None
            pos += 8
        data, end = _sequence(raw, pos + 4, item)  # after data_offset
    except (struct.error, ValueError, IndexError):
        return None
    return (end - item * len(data), len(data)) if 0 <= len(raw) - end <= 3 else None


# -- CDR pieces --------------------------------------------------------------------------------------
def strings(raw: bytes, pos: int, count: int | None = None) -> tuple[list[str] | None, int]:
    """A string sequence (or `count` strings) at `pos` (4-aligned); None when a string is malformed."""
    if count is None:
        (count,) = _U32.unpack_from(raw, pos)
        pos += 4
    out = []
    for _ in range(count):
        (n,) = _U32.unpack_from(raw, pos)
        if not n or raw[pos + 3 + n]:  # the length counts a terminating NUL
            return None, pos
        out.append(raw[pos + 4 : pos + 3 + n].decode())
        pos = (pos + 7 + n) & ~3
    return out, pos


def _sequence(raw: bytes, pos: int, size: int) -> tuple[np.ndarray, int]:
    """A float sequence at `pos`: a 4-aligned count, then the values aligned to their size (CDR
    alignment counts from the end of the 4-byte encapsulation header; an empty one has no padding)."""
    pos = (pos + 3) & ~3
    (count,) = _U32.unpack_from(raw, pos)
    dtype = "<f8" if size == 8 else "<f4"
    if not count:
        return np.zeros(0, dtype), pos + 4
    pos = 4 + ((pos + size - 1) & -size)  # pos + 4 (after the count) aligned, relative to offset 4
    return np.frombuffer(raw, dtype, count, pos), pos + size * count
