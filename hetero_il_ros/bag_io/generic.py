"""Generic robot bags: the state on one or more topics, the action on another, paired by time.

Message types and fields: `fields.py` (JointState by joint name, Float32/64MultiArray, Twist(Stamped),
Odometry, Pose(Stamped), Joy, JointTrajectory, any numeric field by path). Several state topics are
concatenated, each one's latest message before a state of the first (within the tolerance). Each
action is paired with the state before it ("previous": what the operator saw) or the nearest one,
within a tolerance; the header stamp is used where there is a non-zero one, else the bag's receive
time. Episodes come from the data (`episodes.py`).

Speed: JointState and the multi-arrays are decoded straight from little-endian CDR. Messages of one
topic nearly always have one byte length (same joints, same frame), and then the whole topic is
decoded as one numpy matrix, joints matched to their names column by column, which keeps pace with
the raw read (bench/ingest_speed.py); otherwise message by message. Anything not in the plain
layout (other endianness, odd lengths, bad strings) goes to rosbags, so results and errors are
rosbags' own. Every other type goes through rosbags' deserialiser.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hetero_il_ros.bag_io.bag_source import BagSource, first_line
from hetero_il_ros.bag_io.episodes import gap_episodes, marker_episodes, steps_within
from hetero_il_ros.bag_io.fields import JOINT_FIELDS, JOINT_STATE, extract, fields_of, header_stamp, parse_topic
from hetero_il_ros.bag_io.fleet_options import EPISODE_RULES, PAIRINGS, FleetOptions
from hetero_il_ros.bag_io.reader import BagReadError, DemoRecording

ITEM_SIZE = {"std_msgs/msg/Float64MultiArray": 8, "std_msgs/msg/Float32MultiArray": 4}
FAST_DECODE = True  # the CDR decoders below; off, every message goes through rosbags (the benchmark's baseline)
_U32 = struct.Struct("<I")
_TIME_AND_LENGTH = struct.Struct("<iII")


@dataclass
class Series:
    """One topic decoded: receive-or-header times (sorted) and one row of numbers per message."""

    stamps: np.ndarray  # (n,) int64 ns
    values: np.ndarray  # (n, d) float64
    problems: list[str] = field(default_factory=list)
    rejected: int = 0


def read_generic_bag(
    path: str | Path,
    state_topic: str | Sequence[str],
    action_topic: str,
    demonstrator_id: str,
    joint_names: Sequence[str] = (),
    with_velocity: bool = False,
    pairing: str = "previous",
    tolerance_s: float = 0.05,
) -> DemoRecording:
    """One bag with the usual settings spelled out; `read_bag` takes every fleet option."""
    options = FleetOptions(
        state_topic=(state_topic,) if isinstance(state_topic, str) else tuple(state_topic),
        action_topic=action_topic,
        joint_names=tuple(joint_names),
        with_velocity=with_velocity,
        pairing=pairing,
        tolerance_s=tolerance_s,
    )
    return read_bag(path, options, demonstrator_id)


def read_bag(path: str | Path, options: FleetOptions, demonstrator_id: str) -> DemoRecording:
    """The paired samples of one generic bag, with its episodes found as `options` says."""
    if options.pairing not in PAIRINGS:
        raise ValueError(f"pairing must be one of {', '.join(PAIRINGS)}, got {options.pairing!r}")
    if options.episode_rule not in EPISODE_RULES:
        raise ValueError(f"episode_rule must be one of {', '.join(EPISODE_RULES)}, got {options.episode_rule!r}")
    if not options.state_topic or not options.action_topic:
        raise ValueError("generic bags need both a state topic and an action topic (--state-topic, --action-topic)")
    path = Path(path)
    source = BagSource(path)
    specs = [parse_topic(s) for s in options.state_topic]
    action_topic, action_fields = parse_topic(options.action_topic)
    topics = [t for t, _ in specs] + [action_topic]
    if options.episode_rule == "topic":
        if not options.episode_topic:
            raise ValueError("episode_rule 'topic' needs an episode_topic")
        topics.append(options.episode_topic)
    types = {t: source.require(t) for t in topics}
    tolerance = int(options.tolerance_s * 1e9)
    try:
        raw = source.raw(tuple(dict.fromkeys(topics)))
        series = [
            _decode(source, raw[t], types[t], fields_of(types[t], f, options.with_velocity), options.joint_names)
            for t, f in specs
        ]
        # one topic for both: every message is a state, as when each message went to the first match
        action_raw = raw[action_topic] if action_topic not in dict(specs) else ([], [])
        actions = _decode(source, action_raw, types[action_topic], fields_of(types[action_topic], action_fields), ())
        markers = np.asarray(raw[options.episode_topic][1], np.int64) if options.episode_rule == "topic" else None
    except (BagReadError, ValueError) as err:
        raise BagReadError(str(err) if str(err).startswith(str(path)) else f"{path}: {err}") from err
    except Exception as err:
        raise BagReadError(f"{path}: unreadable ({type(err).__name__}: {first_line(err)})") from err
    problems = [p for s in (*series, actions) for p in s.problems]
    state = _concatenate(series, options.pairing, tolerance, problems)
    if not len(state.stamps) or not len(actions.stamps):
        raise BagReadError(
            f"{path}: {len(state.stamps)} state and {len(actions.stamps)} action messages: nothing to pair"
        )
    if options.episode_rule == "gap":
        state_episodes = gap_episodes(state.stamps, options.episode_gap_factor, options.episode_gap_s)
    elif options.episode_rule == "topic":
        state_episodes = marker_episodes(state.stamps, markers)
    else:
        state_episodes = np.zeros(len(state.stamps), np.uint32)
    idx = pair_by_time(state.stamps, actions.stamps, options.pairing, tolerance)
    paired = idx >= 0
    if (~paired).any():
        within = f"within {options.tolerance_s} s ({options.pairing})"
        problems.append(f"{(~paired).sum()} actions had no state {within} and were dropped")
    episodes = state_episodes[idx[paired]]
    return DemoRecording(
        path,
        demonstrator_id,
        state.values[idx[paired]].astype(np.float32),
        actions.values[paired].astype(np.float32),
        np.unique(episodes, return_inverse=True)[1].astype(np.uint32),  # numbered from 0 without holes
        steps_within(episodes),
        actions.stamps[paired],
        rejected=int((~paired).sum() + actions.rejected),
        problems=problems,
    )


def _concatenate(series: list[Series], pairing: str, tolerance_ns: int, problems: list[str]) -> Series:
    """The first state topic's messages, each with the other topics' matching messages appended."""
    first = series[0]
    if len(series) == 1:
        return first
    keep = np.ones(len(first.stamps), bool)
    parts = [first.values]
    for other in series[1:]:
        idx = pair_by_time(other.stamps, first.stamps, pairing, tolerance_ns) if len(other.stamps) else None
        if idx is None:
            keep[:] = False
            parts.append(np.zeros((len(first.stamps), other.values.shape[1] if other.values.ndim == 2 else 0)))
            continue
        keep &= idx >= 0
        parts.append(other.values[np.maximum(idx, 0)])
    if (~keep).any():
        problems.append(f"{(~keep).sum()} states lacked a message of every state topic within the tolerance")
    return Series(first.stamps[keep], np.hstack(parts)[keep])


def _decode(source: BagSource, raw: tuple[list[bytes], list[int]], msgtype: str, fields, joint_names) -> Series:
    """One topic's messages as numbers, sorted by time; rows of an odd length dropped and reported."""
    raws, log_times = raw
    problems: list[str] = []
    if not raws:
        return Series(np.zeros(0, np.int64), np.zeros((0, 0)), problems)
    kept = np.arange(len(raws))
    if msgtype == JOINT_STATE and all(f in JOINT_FIELDS for f in fields):
        stamps, rows, kept, names = _joint_states(source, raws, tuple(joint_names), fields)
        if len(kept) < len(raws):
            lack = f"{'/'.join(fields)} of some of the joints {list(names)}"
            problems.append(f"{len(raws) - len(kept)} state messages lack the {lack}")
    elif msgtype in ITEM_SIZE and fields == ("data",):
        stamps, rows = np.zeros(len(raws), np.int64), _multiarrays(source, raws, msgtype)
    else:
        stamps, rows = np.zeros(len(raws), np.int64), []
        for i, data in enumerate(raws):
            msg = source.deserialize(data, msgtype)
            stamps[i] = header_stamp(msg)
            rows.append(np.array([x for f in fields for x in extract(msg, f)], np.float64))
    if not isinstance(rows, np.ndarray):  # message by message: keep the commonest length
        lengths = np.array([len(r) for r in rows], np.int64)
        dim = int(np.bincount(lengths).argmax()) if len(lengths) else 0
        same = lengths == dim
        if (~same).any():
            problems.append(f"{(~same).sum()} messages of {msgtype} with other than {dim} values dropped")
        rows = np.array([r for r, k in zip(rows, same, strict=True) if k]).reshape(int(same.sum()), dim)
        stamps, kept = stamps[same], kept[same]
    if len(rows) and rows.shape[1] == 0:
        raise ValueError(f"{msgtype} fields {list(fields)} hold no numbers: name numeric fields (TOPIC:FIELD,...)")
    stamps = np.where(stamps > 0, stamps, np.asarray(log_times, np.int64)[kept])
    order = np.argsort(stamps, kind="stable")
    return Series(stamps[order], rows[order], problems, len(raws) - len(rows))


# -- JointState --------------------------------------------------------------------------------------
def _joint_states(source: BagSource, raws: list[bytes], wanted: tuple[str, ...], fields):
    """(header stamps, rows, index of the messages used (the others lack a wanted joint), the joints used):
    the matrix path, else message by message."""
    fast = _joint_states_uniform(raws, wanted, fields) if FAST_DECODE else None
    if fast is not None:
        return fast
    names = list(wanted)
    stamps = np.zeros(len(raws), np.int64)
    rows: list[np.ndarray] = []
    kept: list[int] = []
    last: list = []  # the previous name block (see _joint_state)
    seen, order = None, None  # the names `order` was computed for (the same object while they repeat)
    for i, data in enumerate(raws):
        decoded = _joint_state(data, last) if FAST_DECODE else None
        if decoded is None:
            msg = source.deserialize(data, JOINT_STATE)
            decoded = header_stamp(msg), list(msg.name), (msg.position, msg.velocity, msg.effort)
        stamp, msg_names, sequences = decoded
        if msg_names is not seen:
            names = names or list(msg_names)
            index = {n: j for j, n in enumerate(msg_names)}
            seen = msg_names
            order = None if any(n not in index for n in names) else np.array([index[n] for n in names], np.intp)
        chosen = [np.asarray(sequences[JOINT_FIELDS.index(f)], np.float64) for f in fields]
        if order is None or any(len(c) != len(msg_names) for c in chosen):
            continue
        stamps[len(rows)] = stamp
        kept.append(i)
        rows.append(np.concatenate([c[order] for c in chosen]))
    return stamps[: len(rows)], rows, np.array(kept, np.intp), names


def _joint_states_uniform(raws: list[bytes], wanted: tuple[str, ...], fields):
    """Every message of one byte length and one layout: decode all as one matrix, else None."""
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
        names, pos = _strings(raw, names_at)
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


def _joint_state(raw: bytes, last: list) -> tuple[int, list[str], tuple[np.ndarray, ...]] | None:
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
            names, end = _strings(raw, pos)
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
def _multiarrays(source: BagSource, raws: list[bytes], msgtype: str) -> np.ndarray | list[np.ndarray]:
    """`data` of each message: one matrix when all share the first one's layout, else a list."""
    item = ITEM_SIZE[msgtype]
    layout = _multiarray_layout(raws[0], item) if FAST_DECODE else None
    length = len(raws[0])
    if layout is not None and all(len(r) == length for r in raws):
        at, count = layout
        buf = np.frombuffer(b"".join(raws), np.uint8).reshape(len(raws), length)
        if (buf[:, :at] == buf[0, :at]).all():  # same dims, labels, offset and length
            dtype = "<f8" if item == 8 else "<f4"
            return buf[:, at : at + item * count].copy().view(dtype).astype(np.float64).reshape(len(raws), count)
    return [np.asarray(_multiarray(r, msgtype, source), np.float64) for r in raws]


def _multiarray_layout(raw: bytes, item: int) -> tuple[int, int] | None:
    """(offset, count) of `data` in one plain little-endian multi-array message; None otherwise."""
    try:
        if raw[:2] != b"\x00\x01":
            return None
        (dims,) = _U32.unpack_from(raw, 4)
        pos = 8
        for _ in range(dims):  # MultiArrayDimension: label, size, stride
            labels, pos = _strings(raw, pos, 1)
            if labels is None:
                return None
            pos += 8
        data, end = _sequence(raw, pos + 4, item)  # after data_offset
    except (struct.error, ValueError, IndexError):
        return None
    return (end - item * len(data), len(data)) if 0 <= len(raw) - end <= 3 else None


def _multiarray(raw: bytes, msgtype: str, source: BagSource) -> np.ndarray:
    """`data` of one Float32/64MultiArray; the layout (dims, offset) is skipped."""
    layout = _multiarray_layout(raw, ITEM_SIZE[msgtype]) if FAST_DECODE else None
    if layout is None:
        return source.deserialize(raw, msgtype).data
    at, count = layout
    return np.frombuffer(raw, "<f8" if ITEM_SIZE[msgtype] == 8 else "<f4", count, at)


# -- CDR pieces --------------------------------------------------------------------------------------
def _strings(raw: bytes, pos: int, count: int | None = None) -> tuple[list[str] | None, int]:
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


def pair_by_time(state_t: np.ndarray, action_t: np.ndarray, pairing: str, tolerance_ns: int) -> np.ndarray:
    """For each action, the index of its state (sorted `state_t`), or -1 when none is close enough."""
    prev = np.searchsorted(state_t, action_t, side="right") - 1
    if pairing == "previous":
        idx = prev
    else:
        nxt = np.minimum(prev + 1, len(state_t) - 1)
        prev_c = np.maximum(prev, 0)
        use_next = np.abs(state_t[nxt] - action_t) < np.abs(action_t - state_t[prev_c])
        idx = np.where((prev < 0) | use_next, nxt, prev_c)
    ok = (idx >= 0) & (np.abs(action_t - state_t[np.maximum(idx, 0)]) <= tolerance_ns)
    return np.where(ok, idx, -1)
