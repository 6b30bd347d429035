"""Generic robot bags: the state on one or more topics, the action on another, paired by time.

Message types and fields: `fields.py` (JointState by joint name, Float32/64MultiArray, Twist(Stamped),
Odometry, Pose(Stamped), Joy, JointTrajectory, any numeric field by path). Several state topics are
concatenated, each one's latest message before a state of the first (within the tolerance). Each
action is paired with the state before it ("previous": what the operator saw) or the nearest one,
within a tolerance; the header stamp is used where there is a non-zero one, else the bag's receive
time. Episodes come from the data (`episodes.py`).

Speed: JointState and the multi-arrays are decoded straight from little-endian CDR (`fastpath.py`).
Messages of one topic nearly always have one byte length (same joints, same frame), and then the
whole topic is decoded as one numpy matrix, joints matched to their names column by column, which
keeps pace with the raw read; otherwise message by message. Anything not in the plain layout
(other endianness, odd lengths, bad strings) goes to rosbags, so results and errors are rosbags'
own. Every other type goes through rosbags' deserialiser.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hetero_il_ros.bag_io import fastpath
from hetero_il_ros.bag_io.bag_source import BagSource, first_line
from hetero_il_ros.bag_io.episodes import gap_episodes, marker_episodes, steps_within
from hetero_il_ros.bag_io.fields import JOINT_FIELDS, JOINT_STATE, extract, fields_of, header_stamp, parse_topic
from hetero_il_ros.bag_io.fleet_options import EPISODE_RULES, PAIRINGS, FleetOptions
from hetero_il_ros.bag_io.reader import BagReadError, DemoRecording
from hetero_il_ros.core.samples import Samples

ITEM_SIZE = {"std_msgs/msg/Float64MultiArray": 8, "std_msgs/msg/Float32MultiArray": 4}
FAST_DECODE = True  # the CDR decoders of fastpath.py; off, every message goes through rosbags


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
        **Samples.of(
            state.values[idx[paired]],
            actions.values[paired],
            np.unique(episodes, return_inverse=True)[1],  # numbered from 0 without holes
            steps_within(episodes),
            actions.stamps[paired],
        ).record(),
        path=path,
        demonstrator_id=demonstrator_id,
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
    fast = fastpath.joint_states(raws, wanted, fields) if FAST_DECODE else None
    if fast is not None:
        return fast
    names = list(wanted)
    stamps = np.zeros(len(raws), np.int64)
    rows: list[np.ndarray] = []
    kept: list[int] = []
    last: list = []  # the previous name block (see fastpath.joint_state)
    seen, order = None, None  # the names `order` was computed for (the same object while they repeat)
    for i, data in enumerate(raws):
        decoded = fastpath.joint_state(data, last) if FAST_DECODE else None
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


# -- Float32/64MultiArray ----------------------------------------------------------------------------
def _multiarrays(source: BagSource, raws: list[bytes], msgtype: str) -> np.ndarray | list[np.ndarray]:
    """`data` of each message: one matrix when all share the first one's layout, else a list."""
    item = ITEM_SIZE[msgtype]
    matrix = fastpath.multiarrays(raws, item) if FAST_DECODE else None
    if matrix is not None:
        return matrix
    return [np.asarray(_multiarray(r, msgtype, source), np.float64) for r in raws]


def _multiarray(raw: bytes, msgtype: str, source: BagSource) -> np.ndarray:
    """`data` of one Float32/64MultiArray; rosbags' deserialiser when it is not in the plain layout."""
    data = fastpath.multiarray(raw, ITEM_SIZE[msgtype]) if FAST_DECODE else None
    return source.deserialize(raw, msgtype).data if data is None else data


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
