"""Scored bags: a demonstrator's recording, every message unchanged, plus one score per scored sample.

A scored bag is a new rosbag2 folder; the input is only read. Each DemoSample the scorer saw gets a
SampleScore on SCORE_TOPIC with the sample's log time and header, and `index` = the position of
that DemoSample among the bag's messages on the sample topic (log-time order, from 0). Samples
the scorer never saw — rows the dataset dropped for NaN/inf, messages the reader could not
decode — get no score: a made-up value would read as a verdict. Scores are matched to messages
by (episode, step), which survives every row the reader or the dataset dropped.

Written with writer.Rosbag2McapWriter (chunk and data CRCs, as every bag the project writes), so a
garbled chunk is detected on read. Like DemoBagWriter, the bag is built in a hidden staging folder
and renamed into place, and an existing path is refused.
"""

from __future__ import annotations

import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml
from rosbags.highlevel import AnyReader
from rosbags.interfaces import Connection, MessageDefinitionFormat

from hetero_il_ros.bag_io.reader import BagReadError
from hetero_il_ros.bag_io.topics import SAMPLE_TOPIC, SCORE_TOPIC
from hetero_il_ros.bag_io.writer import BagExistsError, Rosbag2McapWriter, Topic, schema_topic
from hetero_il_ros.msg_schemas import DEMO_SAMPLE, SAMPLE_SCORE, typestore

PROGRESS_EVERY = 1000  # messages between progress callbacks


@dataclass(frozen=True)
class ScoredBagSummary:
    path: Path
    messages_copied: int  # every message of the input bag
    scores_written: int
    unscored: int  # DemoSample messages with no score (dropped by the dataset, or undecodable)


def _topic_of(conn: Connection, reader: AnyReader) -> Topic:
    """The connection's own definition and hash; old bags store neither, so they come from the typestore."""
    definition, digest = conn.msgdef.data, conn.digest
    try:
        if conn.msgdef.format == MessageDefinitionFormat.NONE or not definition:
            definition = reader.typestore.generate_msgdef(conn.msgtype, ros_version=2)[0]
        digest = digest or reader.typestore.hash_rihs01(conn.msgtype)
    except KeyError:
        raise BagReadError(
            f"{reader.paths[0]}: topic {conn.topic} ({conn.msgtype}) has no stored definition and the type is unknown"
        ) from None
    encoding = "ros2idl" if conn.msgdef.format == MessageDefinitionFormat.IDL else "ros2msg"
    return Topic(
        conn.topic,
        conn.msgtype,
        definition,
        encoding,
        digest,
        conn.ext.serialization_format,
        conn.ext.offered_qos_profiles,
    )


def write_scored_bag(
    input_bag: str | Path,
    output_bag: str | Path,
    demonstrator_id: str,
    scores: np.ndarray,
    sample_keys: np.ndarray,
    topic: str = SAMPLE_TOPIC,
    progress: Callable[[int], None] | None = None,
) -> ScoredBagSummary:
    """Copy `input_bag` to the new bag `output_bag`, adding `scores[i]` for the sample at `sample_keys[i]`.

    `sample_keys` is (N, 2): the (episode, step) of each score. `progress(n)` is called every
    PROGRESS_EVERY input messages with how many were copied since the last call.
    """
    input_bag, output_bag = Path(input_bag), Path(output_bag)
    if output_bag.exists():
        raise BagExistsError(f"{output_bag} already exists: refusing to write over a bag; choose a new path")
    if not input_bag.exists():
        raise BagReadError(f"{input_bag}: no such bag (expected a rosbag2 folder or a .mcap/.db3 file)")
    scores = np.asarray(scores, np.float32)
    keys = np.asarray(sample_keys, np.int64)
    if scores.ndim != 1 or keys.shape != (len(scores), 2):
        raise ValueError(f"need one (episode, step) per score: {scores.shape} scores, keys of shape {keys.shape}")
    lookup = {(int(e), int(s)): i for i, (e, s) in enumerate(keys)}
    if len(lookup) != len(keys):
        raise ValueError(f"{input_bag}: several scores share an (episode, step); each sample must be scored once")

    staging = output_bag.parent / f".{output_bag.name}.partial"
    shutil.rmtree(staging, ignore_errors=True)
    bag_dir = staging / output_bag.name
    bag_dir.mkdir(parents=True)
    file_name = f"{output_bag.name}.mcap"
    try:
        with (
            AnyReader([input_bag], default_typestore=typestore()) as reader,
            open(bag_dir / file_name, "wb") as stream,
        ):
            writer = Rosbag2McapWriter(stream, "hetero_il_ros scored bag (mcap-python)")
            if any(c.topic == SCORE_TOPIC for c in reader.connections):
                raise ValueError(f"{input_bag} already has {SCORE_TOPIC}: it is a scored bag; score the original")
            channels = {c.id: writer.add_topic(_topic_of(c, reader)) for c in reader.connections}
            score_channel = writer.add_topic(schema_topic(SCORE_TOPIC, SAMPLE_SCORE))
            copied, written, unscored = _copy_with_scores(
                reader, writer, channels, score_channel, topic, demonstrator_id, scores, lookup, progress
            )
            if copied < reader.message_count:
                raise BagReadError(
                    f"{input_bag}: its index lists {reader.message_count} messages but only {copied} could be read; "
                    "refusing to write an incomplete copy"
                )
            provenance = {"hetero_il_ros.scored_from": str(input_bag), "hetero_il_ros.demonstrator_id": demonstrator_id}
            info = writer.metadata(file_name, provenance)
            writer.finish(info)
        if written != len(scores):
            raise ValueError(
                f"{input_bag}: {len(scores) - written} of {len(scores)} scores match no DemoSample (episode, step) "
                f"on {topic}: are these the scores of this bag?"
            )
        (bag_dir / "metadata.yaml").write_text(yaml.safe_dump({"rosbag2_bagfile_information": info}, sort_keys=False))
        bag_dir.rename(output_bag)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return ScoredBagSummary(output_bag, copied, written, unscored)


def _copy_with_scores(
    reader: AnyReader,
    writer: Rosbag2McapWriter,
    channels: dict[int, int],
    score_channel: int,
    topic: str,
    demonstrator_id: str,
    scores: np.ndarray,
    lookup: dict[tuple[int, int], int],
    progress: Callable[[int], None] | None,
) -> tuple[int, int, int]:
    """Every message, raw bytes unchanged, in log-time order; a score right after each scored sample."""
    store = typestore()
    score_cls, header_cls, time_cls = (
        store.types[SAMPLE_SCORE],
        store.types["std_msgs/msg/Header"],
        store.types["builtin_interfaces/msg/Time"],
    )
    copied = written = unscored = ordinal = 0
    scored = np.zeros(len(scores), bool)
    for conn, log_time, raw in reader.messages():
        writer.write(channels[conn.id], log_time, bytes(raw))
        copied += 1
        if progress is not None and copied % PROGRESS_EVERY == 0:
            progress(PROGRESS_EVERY)
        if conn.topic != topic or conn.msgtype != DEMO_SAMPLE:
            continue
        index, ordinal = ordinal, ordinal + 1
        try:
            sample = reader.deserialize(raw, DEMO_SAMPLE)
        except Exception:  # a malformed message: the reader rejected it too, so it was never scored
            unscored += 1
            continue
        row = lookup.get((int(sample.episode), int(sample.step)))
        if row is None:
            unscored += 1
            continue
        if scored[row]:
            raise ValueError(f"episode {sample.episode} step {sample.step} appears twice on {topic}: ambiguous score")
        scored[row] = True
        stamp = sample.header.stamp
        msg = score_cls(
            header=header_cls(stamp=time_cls(sec=stamp.sec, nanosec=stamp.nanosec), frame_id=sample.header.frame_id),
            demonstrator_id=demonstrator_id,
            episode=sample.episode,
            step=sample.step,
            index=index,
            score=float(scores[row]),
        )
        writer.write(score_channel, log_time, bytes(store.serialize_cdr(msg, SAMPLE_SCORE)))
        written += 1
    if progress is not None and copied % PROGRESS_EVERY:
        progress(copied % PROGRESS_EVERY)
    return copied, written, unscored
