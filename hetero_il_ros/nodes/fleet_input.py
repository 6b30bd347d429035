"""The fleet as a node receives it: fleet/demonstrations chunks reassembled (FleetInput), or a
recorded fleet read in-process through ingest's own code (LocalFleet, the scorer's `fleet`).

Any number of ingest nodes may publish; duplicates are dropped and rejected chunks logged by the
assembler's rules (fleet_transport.py). Once the node has taken its dataset (`started`), a chunk
of a demonstrator not seen before cannot be included any more, and the node says so.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Sequence
from typing import Any

from hetero_il_msgs.msg import DemonstrationChunk
from rclpy.node import Node

from hetero_il_ros.app.contracts import FLEET_DEMONSTRATIONS
from hetero_il_ros.app.fleet_ingest import ingest_fleet
from hetero_il_ros.core.dataset import FleetDataset
from hetero_il_ros.fleet_transport import FleetAssembler
from hetero_il_ros.nodes.common import REPLAYED_STREAM, MalformedChunkError, chunk_from_msg


class FleetInput:
    """Subscribes `node` to the demonstrations; `assembler` holds what arrived, `last_chunk` when."""

    def __init__(self, node: Node) -> None:
        self._node = node
        self.assembler = FleetAssembler()
        self.last_chunk = time.monotonic()
        self.started = False
        self.finished: bool | None = None  # a stream is never over
        self.error = ""
        sub = node.create_subscription(DemonstrationChunk, FLEET_DEMONSTRATIONS.used, self._on_chunk, REPLAYED_STREAM)
        self.topic = sub.topic_name  # resolved in the node's namespace

    def _on_chunk(self, msg: DemonstrationChunk) -> None:
        try:
            verdict = self.assembler.add(chunk_from_msg(msg))
        except MalformedChunkError as err:
            self._node.get_logger().error(str(err))
            return
        self.last_chunk = time.monotonic()
        if verdict.startswith("rejected"):
            self._node.get_logger().error(verdict)
        elif verdict == "new" and self.started:
            self._node.get_logger().warning(
                f"chunk for {msg.demonstrator_id!r} arrived after training started: "
                f"restart {self._node.get_name()} to include it"
            )

    def complete(self, ids: Sequence[str]) -> bool:
        """Every one of these demonstrators has arrived whole."""
        done = set(self.assembler.complete())
        return all(i in done for i in ids)

    def dataset(self, ids: Sequence[str]) -> FleetDataset:
        """These demonstrators, in this order (a model's order: its α̂ and the checkpoint digest follow it)."""
        return self.assembler.dataset(ids)

    def describe(self) -> str:
        return f"chunks on {self.topic}"

    def close(self) -> None:
        """Nothing to stop: the subscription goes with the node."""


class LocalFleet:
    """A recorded fleet read here, in a thread, with ingest's code and fleet parameters; `assembler`
    is an empty one until the read is over (`finished`), then holds every accepted demonstrator."""

    def __init__(self, node: Node, location: str, given: dict[str, Any]) -> None:
        """`given`: the fleet parameters set (`declare_fleet_parameters`), as the ingest node takes them."""
        self.location, self.given = location, given
        self.assembler, self._filling = FleetAssembler(), FleetAssembler()
        self.last_chunk = time.monotonic()
        self.started, self.finished, self.error = False, False, ""
        self._stop = threading.Event()
        self._log = node.get_logger()
        self._worker = threading.Thread(target=self._read, name="fleet", daemon=True)
        self._worker.start()

    def _read(self) -> None:
        reports = ingest_fleet(
            self.location, self.given, (), "local", CHUNK, self._log, self._filling.add, stop=self._stop
        )
        if reports is None:
            self.error = f"cannot read the fleet {self.location!r} (see the log above)"
        self.assembler, self.finished = self._filling, True

    def describe(self) -> str:
        return f"reading {self.location!r} in-process"

    def close(self) -> None:
        self._stop.set()
        self._worker.join(timeout=5)


CHUNK = 1 << 20  # samples per chunk read in-process: no message to bound, only the CRC checks to keep


def fleet_source(node: Node, location: str, given: dict[str, Any]) -> FleetInput | LocalFleet:
    """The recorded fleet at `location`, read with the fleet parameters `given`, or (location empty)
    the chunks ingest nodes publish."""
    return LocalFleet(node, location, given) if location else FleetInput(node)
