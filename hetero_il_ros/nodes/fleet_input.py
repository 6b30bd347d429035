"""The fleet as a node receives it: /fleet/demonstrations chunks reassembled, for every node that consumes it.

Any number of ingest nodes may publish; duplicates are dropped and rejected chunks logged by the
assembler's rules (fleet_transport.py). Once the node has taken its dataset (`started`), a chunk
of a demonstrator not seen before cannot be included any more, and the node says so.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

from hetero_il_msgs.msg import DemonstrationChunk
from rclpy.node import Node

from hetero_il_ros.core.dataset import FleetDataset
from hetero_il_ros.fleet_transport import FleetAssembler
from hetero_il_ros.nodes.common import REPLAYED_STREAM, MalformedChunkError, chunk_from_msg
from hetero_il_ros.nodes.ingest import DEMONSTRATIONS


class FleetInput:
    """Subscribes `node` to the demonstrations; `assembler` holds what arrived, `last_chunk` when."""

    def __init__(self, node: Node) -> None:
        self._node = node
        self.assembler = FleetAssembler()
        self.last_chunk = time.monotonic()
        self.started = False
        node.create_subscription(DemonstrationChunk, DEMONSTRATIONS, self._on_chunk, REPLAYED_STREAM)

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
