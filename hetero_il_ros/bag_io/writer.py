"""Writing one demonstrator's recording as a rosbag2 bag in the recording schema.

The bag is written under a hidden temporary name and renamed into place when complete, so a
crash never leaves a half-written bag under the final name, and an existing path is refused:
nothing ever writes over a recording.

MCAP bags are written with the mcap package's writer (`Rosbag2McapWriter`), not rosbags': rosbags'
MCAP chunks carry no CRC, so flipped bits inside a chunk were decoded as plausible garbage. Here
every chunk carries the CRC of its records and the data section one of its own, and chunks are
small (CHUNK_SIZE), so a damaged one costs a few hundred samples, not the bag. Schemas are `ros2msg`
with the full definition text and the folder has a rosbag2 (version 9) metadata.yaml, as rosbag2
writes them, so rosbags' readers and Foxglove open the bag with no type registration.
"""

from __future__ import annotations

import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import BinaryIO

import numpy as np
import yaml
from mcap.writer import CompressionType, Writer
from rosbags.interfaces import Qos
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as RosbagsWriter
from rosbags.rosbag2.metadata import dump_qos_v9

from hetero_il_ros.bag_io.topics import LABEL_TOPIC, SAMPLE_TOPIC
from hetero_il_ros.msg_schemas import DEMO_SAMPLE, OPTIMALITY_LABEL, typestore

STORAGES = ("mcap", "sqlite3")
# uncompressed bytes per MCAP chunk: ~500 DemoSamples of a MuJoCo task with their labels, the most
# one damaged chunk can cost
CHUNK_SIZE = 128 * 1024


class BagExistsError(FileExistsError):
    pass


@dataclass(frozen=True)
class Topic:
    """One rosbag2 connection as it goes into the output: what metadata.yaml and MCAP both need."""

    name: str
    msgtype: str
    definition: str
    encoding: str  # ros2msg | ros2idl
    digest: str  # RIHS01 type hash, '' when unknown
    serialization_format: str
    qos: Sequence[Qos]


class Rosbag2McapWriter:
    """A rosbag2 (version 9) MCAP file with zstd chunks and CRCs; metadata.yaml comes from `metadata()`."""

    def __init__(self, stream: BinaryIO, library: str):
        self._mcap = Writer(
            stream, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD, enable_crcs=True, enable_data_crcs=True
        )
        self._mcap.start(profile="ros2", library=library)
        self._schemas: dict[str, int] = {}
        self._topics: list[Topic] = []
        self._counts: list[int] = []
        self._first, self._last = 2**63 - 1, 0

    def add_topic(self, topic: Topic) -> int:
        if topic.msgtype not in self._schemas:
            self._schemas[topic.msgtype] = self._mcap.register_schema(
                topic.msgtype, topic.encoding, topic.definition.encode()
            )
        qos = yaml.safe_dump(dump_qos_v9(list(topic.qos)), default_flow_style=False, sort_keys=False).strip()
        channel = self._mcap.register_channel(
            topic.name,
            topic.serialization_format,
            self._schemas[topic.msgtype],
            {"offered_qos_profiles": qos, "topic_type_hash": topic.digest},
        )
        self._topics.append(topic)
        self._counts.append(0)
        return channel

    def write(self, channel: int, log_time: int, data: bytes) -> None:
        self._mcap.add_message(channel, log_time, data, log_time)
        self._counts[channel - 1] += 1  # mcap numbers channels 1, 2, ... in registration order
        self._first, self._last = min(self._first, log_time), max(self._last, log_time)

    def metadata(self, file_name: str, custom_data: dict[str, str]) -> dict:
        """The rosbag2_bagfile_information fields rosbag2 (and rosbags' writer) emit, for version 9."""
        count = sum(self._counts)
        start = self._first if count else 0
        duration = self._last - self._first if count else 0
        return {
            "version": 9,
            "storage_identifier": "mcap",
            "relative_file_paths": [file_name],
            "duration": {"nanoseconds": duration},
            "starting_time": {"nanoseconds_since_epoch": start},
            "message_count": count,
            "topics_with_message_count": [
                {
                    "topic_metadata": {
                        "name": t.name,
                        "type": t.msgtype,
                        "serialization_format": t.serialization_format,
                        "offered_qos_profiles": dump_qos_v9(list(t.qos)),
                        "type_description_hash": t.digest,
                    },
                    "message_count": n,
                }
                for t, n in zip(self._topics, self._counts, strict=True)
            ],
            "compression_format": "",  # zstd is inside the MCAP chunks, not around the file
            "compression_mode": "",
            "files": [
                {
                    "path": file_name,
                    "starting_time": {"nanoseconds_since_epoch": start},
                    "duration": {"nanoseconds": duration},
                    "message_count": count,
                }
            ],
            "custom_data": custom_data,
            "ros_distro": "jazzy",
        }

    def finish(self, info: dict) -> None:
        """Embed the metadata in the file as rosbag2 does (a bare .mcap stays self-describing), then close."""
        self._mcap.add_metadata("rosbag2", {"serialized_metadata": yaml.safe_dump(info, sort_keys=False)})
        self._mcap.finish()


def schema_topic(name: str, msgtype: str) -> Topic:
    """A topic of one of our own message types, its definition and hash from the typestore."""
    store = typestore()
    definition = store.generate_msgdef(msgtype, ros_version=2)[0]
    return Topic(name, msgtype, definition, "ros2msg", store.hash_rihs01(msgtype), "cdr", ())


class DemoBagWriter:
    """Context manager: `with DemoBagWriter(path, "op_3") as w: w.write(...)`."""

    def __init__(self, path: str | Path, demonstrator_id: str, storage: str = "mcap", frame_id: str = "world"):
        if storage not in STORAGES:
            raise ValueError(f"storage must be one of {sorted(STORAGES)}, got {storage!r}")
        self.path = Path(path)
        if self.path.exists():
            raise BagExistsError(f"{self.path} already exists: refusing to write over a recording; choose a new path")
        self.demonstrator_id = demonstrator_id
        self.frame_id = frame_id
        self.storage = storage
        # a hidden staging folder beside the target; the bag inside already has its final name, so
        # the storage files named after it need no renaming
        self._staging = self.path.parent / f".{self.path.name}.partial"
        shutil.rmtree(self._staging, ignore_errors=True)
        self._staging.mkdir(parents=True)
        self._tmp = self._staging / self.path.name
        self._store = typestore()
        self._sample_cls = self._store.types[DEMO_SAMPLE]
        self._label_cls = self._store.types[OPTIMALITY_LABEL]
        self._header = self._store.types["std_msgs/msg/Header"]
        self._time = self._store.types["builtin_interfaces/msg/Time"]
        self.count = 0

    def __enter__(self) -> DemoBagWriter:
        if self.storage == "mcap":
            self._tmp.mkdir()
            self._file_name = f"{self.path.name}.mcap"
            self._stream = open(self._tmp / self._file_name, "wb")
            self._mcap = Rosbag2McapWriter(self._stream, "hetero_il_ros recorder (mcap-python)")
            self._put = self._mcap.write
        else:
            self._writer = RosbagsWriter(self._tmp, version=9, storage_plugin=StoragePlugin.SQLITE3)
            self._writer.open()
            self._put = self._writer.write
        self._open_topics()
        return self

    def _open_topics(self) -> None:
        """The topics this bag carries (a subclass writing other messages names its own)."""
        self._samples = self._add_topic(SAMPLE_TOPIC, DEMO_SAMPLE)
        self._labels = self._add_topic(LABEL_TOPIC, OPTIMALITY_LABEL)

    def _add_topic(self, name: str, msgtype: str):
        """A handle for `_put`, on whichever storage this bag uses."""
        if self.storage == "mcap":
            return self._mcap.add_topic(schema_topic(name, msgtype))
        return self._writer.add_connection(name, msgtype, typestore=self._store)

    def write(
        self, episode: int, step: int, stamp_ns: int, state: np.ndarray, action: np.ndarray, optimal: bool | None = None
    ) -> None:
        """One step; `optimal` (ground truth, simulated fleets only) goes to the evaluation topic."""
        header = self._header(
            stamp=self._time(sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000), frame_id=self.frame_id
        )
        msg = self._sample_cls(
            header=header,
            demonstrator_id=self.demonstrator_id,
            episode=episode,
            step=step,
            state=np.asarray(state, np.float32),
            action=np.asarray(action, np.float32),
        )
        self._put(self._samples, stamp_ns, bytes(self._store.serialize_cdr(msg, DEMO_SAMPLE)))
        if optimal is not None:
            label = self._label_cls(
                header=header, demonstrator_id=self.demonstrator_id, episode=episode, step=step, optimal=bool(optimal)
            )
            self._put(self._labels, stamp_ns, bytes(self._store.serialize_cdr(label, OPTIMALITY_LABEL)))
        self.count += 1

    def write_raw(self, stamp_ns: int, sample: bytes, label: bytes | None = None) -> None:
        """One step as already serialised DemoSample (and OptimalityLabel) bytes, copied unchanged."""
        self._put(self._samples, stamp_ns, sample)
        if label is not None:
            self._put(self._labels, stamp_ns, label)
        self.count += 1

    def __exit__(self, exc_type: type | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        try:
            if self.storage == "mcap":
                with self._stream:
                    info = self._mcap.metadata(self._file_name, {})
                    self._mcap.finish(info)
                (self._tmp / "metadata.yaml").write_text(
                    yaml.safe_dump({"rosbag2_bagfile_information": info}, sort_keys=False)
                )
            else:
                self._writer.close()
            if exc_type is None:
                self._tmp.rename(self.path)
        finally:
            shutil.rmtree(self._staging, ignore_errors=True)
