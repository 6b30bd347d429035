"""Reading recordings in our schema into arrays, fast, and saying exactly what was wrong.

Fast path: a bag that is one indexed MCAP file is read chunk by chunk without rosbags' message
iterator (`read_indexed_mcap`; other storages go through rosbags). All DemoSample messages of one
demonstrator have the same byte layout (same strings, same dims), so the CDR bytes are decoded as
one numpy matrix instead of message by message — about 3x faster than per-message
deserialisation. When the layouts differ, each message is decoded on its own and the malformed
ones are rejected with a reason.

Damage is reported, never silent. An MCAP file is streamed record by record (`scan_mcap`), so a
chunk whose CRC fails, or that does not decompress, costs only its own messages, and a truncated
file gives up only its incomplete tail; each loss is in `problems` by bag, chunk and sample range.
Chunks without a CRC (bags written by rosbags) cannot show damage by themselves: their decoded rows
are checked instead (finite, (episode, step) strictly increasing) and implausible ones rejected. A
bag with nothing salvageable raises BagReadError.
"""

from __future__ import annotations

import struct
import zlib
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml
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
    raws, stamps, problems, unchecked = _raw_messages(path, topic, DEMO_SAMPLE)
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
    suspect = _implausible_rows(states, actions, episodes, steps, unchecked[keep])
    if suspect.any():
        first = int(np.flatnonzero(suspect)[0])
        problems.append(
            f"{path}: {int(suspect.sum())} samples from chunks without a CRC rejected as damaged (not finite, or "
            f"episode/step out of order), first: sample {int(keep[first])} (episode {episodes[first]} step "
            f"{steps[first]}); rewrite the bag with this version to get CRCs"
        )
        good = ~suspect
        ids = [i for i, g in zip(ids, good, strict=True) if g]
        states, actions, episodes, steps, keep = states[good], actions[good], episodes[good], steps[good], keep[good]
        if not len(keep):
            raise BagReadError(f"{path}: every sample on {topic} was rejected ({'; '.join(problems)})")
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
        rejected=len(rejected_reasons) + int(suspect.sum()),
        problems=problems,
    )


def _implausible_rows(
    states: np.ndarray, actions: np.ndarray, episodes: np.ndarray, steps: np.ndarray, unchecked: np.ndarray
) -> np.ndarray:
    """Rows from CRC-less storage that damage would explain: non-finite values, or an (episode, step)
    that breaks the recording's strictly increasing order (both rows of a broken pair are suspect:
    which of the two is garbage cannot be told). Rows whose chunk CRC matched are never suspect."""
    if not unchecked.any():
        return np.zeros(len(states), bool)
    bad = ~(np.isfinite(states).all(axis=1) & np.isfinite(actions).all(axis=1))
    ep, st = episodes[:-1], steps[:-1]
    broken = np.flatnonzero((episodes[1:] < ep) | ((episodes[1:] == ep) & (steps[1:] <= st)))
    bad[broken] = True
    bad[broken + 1] = True
    return bad & unchecked


def read_labels(path: str | Path, topic: str = LABEL_TOPIC) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ground truth of a simulated fleet: (episodes, steps, optimal). Evaluation code only."""
    path = Path(path)
    raws, _, problems, _ = _raw_messages(path, topic, OPTIMALITY_LABEL)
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


def _raw_messages(path: Path, topic: str, msgtype: str) -> tuple[list[bytes], list[int], list[str], np.ndarray]:
    """Raw messages of `topic`, their log times, what was wrong, and per message whether it must be
    validated after decoding (it came from a chunk without a CRC, so damage would go unnoticed)."""
    if not path.exists():
        raise BagReadError(f"{path}: no such bag (expected a rosbag2 folder or a .mcap/.db3 file)")
    mcap_file = single_mcap(path)
    scan = scan_mcap(mcap_file, (topic,)) if mcap_file else None
    if scan is not None:
        _check_topic(path, topic, msgtype, scan.channels)
        raws, stamps, unchecked = scan.found[topic]
        problems = scan.problems(path, topic, _expected_count(path, topic))
        order = np.argsort(np.asarray(stamps, np.int64), kind="stable")  # log-time order, ties in file order
        if (order != np.arange(len(order))).any():
            raws, stamps, unchecked = (
                [raws[i] for i in order],
                [stamps[i] for i in order],
                [unchecked[i] for i in order],
            )
        return raws, stamps, problems, np.asarray(unchecked, bool)
    problems: list[str] = []
    raws: list[bytes] = []
    stamps: list[int] = []
    try:
        with AnyReader([path], default_typestore=typestore()) as reader:
            conns = [c for c in reader.connections if c.topic == topic]
            _check_topic(path, topic, msgtype, {c.id: (c.topic, c.msgtype) for c in reader.connections})
            expected = sum(c.msgcount for c in conns)
            for _, stamp, raw in reader.messages(connections=conns):
                raws.append(bytes(raw))
                stamps.append(stamp)
            if len(raws) < expected:
                problems.append(
                    f"the bag index lists {expected} messages on {topic} but only {len(raws)} could be "
                    f"read: {expected - len(raws)} lost to damage"
                )
    except BagReadError:
        raise
    except Exception as err:  # rosbags raises many types on damage (sqlite3: "database disk image is malformed")
        databases = [path] if path.suffix == ".db3" else sorted(path.glob("*.db3")) if path.is_dir() else []
        if not databases:
            raise BagReadError(f"{path}: unreadable ({type(err).__name__}: {err})") from err
        raws, stamps, note = _salvage_sqlite(databases, topic)
        problems.append(f"{path}: unreadable as a whole ({type(err).__name__}: {err}); {note}")
    return raws, stamps, problems, np.ones(len(raws), bool)  # sqlite3 and rosbags' paths check nothing


def _salvage_sqlite(databases: list[Path], topic: str) -> tuple[list[bytes], list[int], str]:
    """The intact rows of `topic` in damaged rosbag2 sqlite3 files, read-only, scanned by message id.

    A range of ids that raises is halved until the unreadable ids are isolated, so a damaged page
    costs only the rows stored on it."""
    import sqlite3

    raws: list[bytes] = []
    stamps: list[int] = []
    lost: list[str] = []

    def scan(con, topic_id: int, lo: int, hi: int) -> None:
        try:
            rows = con.execute(
                "SELECT timestamp, data FROM messages WHERE topic_id = ? AND id >= ? AND id < ? ORDER BY id",
                (topic_id, lo, hi),
            ).fetchall()
        except sqlite3.DatabaseError:
            if hi - lo == 1:
                lost.append(str(lo))
                return
            mid = (lo + hi) // 2
            scan(con, topic_id, lo, mid)
            scan(con, topic_id, mid, hi)
            return
        stamps.extend(int(t) for t, _ in rows)
        raws.extend(bytes(d) for _, d in rows)

    for db in databases:
        try:
            con = sqlite3.connect(f"file:{db}?mode=ro&immutable=1", uri=True)  # never writes to the input
            try:
                found = con.execute("SELECT id FROM topics WHERE name = ?", (topic,)).fetchone()
                last = con.execute("SELECT max(id) FROM messages").fetchone()[0] if found else None
                if last is not None:
                    for lo in range(0, last + 1, SQLITE_SCAN_IDS):
                        scan(con, found[0], lo, lo + SQLITE_SCAN_IDS)
            finally:
                con.close()
        except sqlite3.DatabaseError as err:
            lost.append(f"all of {db.name} ({err})")
    where = f"; unreadable message ids: {', '.join(lost[:10])}{' ...' if len(lost) > 10 else ''}" if lost else ""
    return raws, stamps, f"salvaged {len(raws)} messages by scanning the messages table{where}"


SQLITE_SCAN_IDS = 1000  # message ids per salvage query


def _check_topic(path: Path, topic: str, msgtype: str, channels: dict[int, tuple[str, str]]) -> None:
    types = [t for name, t in channels.values() if name == topic]
    if not types:
        found = sorted({f"{name} ({t})" for name, t in channels.values()})
        raise BagReadError(
            f"{path}: no topic {topic}; the bag has {', '.join(found) or 'no readable topics'}. "
            "Map the right topic in the ingest parameters"
        )
    if any(t != msgtype for t in types):
        raise BagReadError(f"{path}: topic {topic} carries {types[0]}, expected {msgtype}")


def _expected_count(path: Path, topic: str) -> int | None:
    """How many messages metadata.yaml says `topic` has (None: no metadata, e.g. a bare .mcap file)."""
    meta = path / "metadata.yaml" if path.is_dir() else None
    if meta is None or not meta.is_file():
        return None
    try:
        info = yaml.safe_load(meta.read_text())["rosbag2_bagfile_information"]
        return sum(
            t["message_count"] for t in info["topics_with_message_count"] if t["topic_metadata"]["name"] == topic
        )
    except (yaml.YAMLError, KeyError, TypeError):
        return None


def single_mcap(path: Path) -> Path | None:
    """The bag's storage file when it is one MCAP file (the fast path can take it), else None."""
    if path.is_file():
        return path if path.suffix == ".mcap" else None
    files = [f for f in path.iterdir() if f.name.endswith((".mcap", ".db3")) or ".mcap." in f.name]
    return files[0] if len(files) == 1 and files[0].suffix == ".mcap" else None


def read_indexed_mcap(file: Path, topics: tuple[str, ...]) -> dict[str, tuple[list[bytes], list[int]]] | None:
    """Raw messages of `topics` from an MCAP file, per topic in log-time order (ties in file order);
    None when the file has no chunks (left to rosbags). Any damage raises ValueError naming the chunk.

    About 3x faster than rosbags' message iterator (bench/ingest_speed.py), and it finds messages by
    the file's own channel ids, where rosbags 0.11.9 matches them to metadata.yaml's topic order and
    reads nothing from some rosbag2-written bags."""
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
_U16, _U32, _U64 = struct.Struct("<H"), struct.Struct("<I"), struct.Struct("<Q")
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
