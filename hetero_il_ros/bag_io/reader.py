"""Reading recordings in our schema into arrays, fast, and saying exactly what was wrong.

Fast path (`fastpath.py`): a bag that is one MCAP file is streamed record by record without
rosbags' message iterator (other storages go through rosbags), and when all DemoSample messages of
one demonstrator have the same byte layout (same strings, same dims), which is the rule, their CDR
bytes are decoded as one numpy matrix. When the layouts differ, each message is decoded on its own
by rosbags and the malformed ones are rejected with a reason.

Damage is reported, never silent. The MCAP stream (`fastpath.scan_mcap`) loses a chunk whose CRC
fails, or that does not decompress, with only its own messages, and a truncated file only its
incomplete tail; each loss is in `problems` by bag, chunk and sample range.
Chunks without a CRC (bags written by rosbags) cannot show damage by themselves: their decoded rows
are checked instead (finite, (episode, step) strictly increasing) and implausible ones rejected. A
bag with nothing salvageable raises BagReadError.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml
from rosbags.highlevel import AnyReader

from hetero_il_ros.bag_io.fastpath import demo_samples, scan_mcap, single_mcap
from hetero_il_ros.bag_io.topics import LABEL_TOPIC, SAMPLE_TOPIC
from hetero_il_ros.core.samples import Samples
from hetero_il_ros.msg_schemas import DEMO_SAMPLE, OPTIMALITY_LABEL, typestore


class BagReadError(RuntimeError):
    """The recording cannot be used at all; the message says which file and why."""


@dataclass(frozen=True, kw_only=True)
class DemoRecording(Samples):
    """One bag's samples (every per-row field set: episodes, steps, receive stamps) and what
    reading it found: how many messages were rejected, and why."""

    path: Path
    demonstrator_id: str
    rejected: int = 0
    problems: list[str] = field(default_factory=list)


def read_demo_bag(path: str | Path, topic: str = SAMPLE_TOPIC) -> DemoRecording:
    """All DemoSample messages on `topic` of the bag at `path` (a bag folder or a .mcap/.db3 file)."""
    path = Path(path)
    raws, stamps, problems, unchecked = _raw_messages(path, topic, DEMO_SAMPLE)
    if not raws:
        raise BagReadError(
            f"{path}: topic {topic} has no readable messages" + (f" ({'; '.join(problems)})" if problems else "")
        )
    decoded = demo_samples(raws)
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
        **Samples.of(states, actions, episodes, steps, np.asarray(stamps, np.int64)[keep]).record(),
        path=path,
        demonstrator_id=demo_id,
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
