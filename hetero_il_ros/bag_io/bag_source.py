"""Any rosbag2 bag opened for its raw messages, without parsing the type definitions of topics we do not read.

rosbags' AnyReader parses every stored definition when it opens a bag, so one topic it cannot
parse (rosbag2 records service events with their .srv text) makes the whole bag unreadable, with a
multi-line parse error. Here the topics are listed from the MCAP summary or metadata.yaml, only
the types actually decoded are looked up: in the Jazzy typestore first (old sqlite3 bags store no
definitions at all), else from the definition the bag stores.
"""

from __future__ import annotations

import re
from pathlib import Path

from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore

from hetero_il_ros.bag_io.fastpath import read_indexed_mcap, single_mcap
from hetero_il_ros.bag_io.reader import BagReadError


class BagSource:
    """`topics` (topic -> message type) and `raw(topics)`; `deserialize(raw, msgtype)` for what needs it."""

    def __init__(self, path: Path) -> None:
        self.path = path
        if not path.exists():
            raise BagReadError(f"{path}: no such bag (expected a rosbag2 folder or a .mcap/.db3 file)")
        self._mcap = single_mcap(path)
        self._definitions: dict[str, tuple[str, str]] = {}  # msgtype -> (format, text)
        try:
            self.topics = self._mcap_topics() if self._mcap else None
            if self.topics is None:
                with Reader(path) as reader:
                    self.topics = {c.topic: c.msgtype for c in reader.connections}
                    for c in reader.connections:
                        self._definitions[c.msgtype] = (c.msgdef.format.name, c.msgdef.data)
        except BagReadError:
            raise
        except Exception as err:  # rosbags raises many types on a bag it cannot open
            raise BagReadError(
                f"{path}: not a readable rosbag2 bag ({type(err).__name__}: {first_line(err)})"
            ) from None
        self._store = get_typestore(Stores.ROS2_JAZZY)

    def _mcap_topics(self) -> dict[str, str] | None:
        from mcap.reader import make_reader

        with open(self._mcap, "rb") as fh:
            try:
                summary = make_reader(fh).get_summary()
            except Exception:
                return None
        if summary is None or not summary.channels:
            return None
        topics = {}
        for ch in summary.channels.values():
            schema = summary.schemas.get(ch.schema_id)
            if schema is not None:
                topics[ch.topic] = schema.name
                self._definitions[schema.name] = (schema.encoding, schema.data.decode(errors="replace"))
        return topics

    def describe(self) -> str:
        """Every topic, then their types, on one line."""
        if not self.topics:
            return "no topics"
        names = sorted(self.topics)
        return f"{', '.join(names)} (types {', '.join(dict.fromkeys(self.topics[t] for t in names))})"

    def require(self, topic: str) -> str:
        """The message type on `topic`, or BagReadError naming what the bag has instead."""
        if topic not in self.topics:
            raise BagReadError(f"{self.path}: no topic {topic}; the bag has {self.describe()}")
        return self.topics[topic]

    def raw(self, topics: tuple[str, ...]) -> dict[str, tuple[list[bytes], list[int]]]:
        """Raw CDR messages and log times per topic, in log-time order; the fast MCAP path when it applies."""
        fast = read_indexed_mcap(self._mcap, topics) if self._mcap else None
        if fast is not None:
            return fast
        out: dict[str, tuple[list[bytes], list[int]]] = {t: ([], []) for t in topics}
        with Reader(self.path) as reader:
            conns = [c for c in reader.connections if c.topic in topics]
            for conn, log_time, data in reader.messages(connections=conns):
                out[conn.topic][0].append(data)
                out[conn.topic][1].append(log_time)
        return out

    def deserialize(self, raw: bytes, msgtype: str):
        if msgtype not in self._store.types:
            self._register(msgtype)
        return self._store.deserialize_cdr(raw, msgtype)

    def _register(self, msgtype: str) -> None:
        fmt, text = self._definitions.get(msgtype, ("", ""))
        try:
            if fmt.lower() in ("idl", "ros2idl"):
                types = get_types_from_idl(text)
            else:  # the type, then each type it uses after a line of '=' and "MSG: pkg/msg/Name"
                types = {}
                for i, part in enumerate(re.split(r"^=+\s*$", text, flags=re.MULTILINE)):
                    name, body = (msgtype, part) if i == 0 else part.strip().split("\n", 1)
                    types.update(get_types_from_msg(body, name.removeprefix("MSG:").strip()))
            self._store.register(types)
        except Exception as err:
            raise BagReadError(
                f"{self.path}: type {msgtype} is not a ROS 2 Jazzy type and its stored definition does not parse "
                f"({type(err).__name__}: {first_line(err)})"
            ) from err


def first_line(err: Exception) -> str:
    """The first line of an error's message: rosbags' parse errors run to many lines."""
    return str(err).strip().splitlines()[0] if str(err).strip() else ""
