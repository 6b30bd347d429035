"""ingest: reads a fleet's recordings and publishes them, in chunks, for the scorer and the trainer.

Publishes on fleet/demonstrations (reliable, transient-local, keep-all: a scorer that starts after
ingest finished still receives every chunk — so this node stays up after publishing) and a latched
fleet/ingest_summary: per demonstrator, samples accepted and rejected, with reasons (names: see
app/contracts.py). What is read and how: app/fleet_ingest.py, shared with a scorer given `fleet`.
"""

from __future__ import annotations

import threading

from hetero_il_msgs.msg import DemonstrationChunk, IngestReport, IngestSummary
from rclpy.node import Node

from hetero_il_ros.app.contracts import FLEET_DEMONSTRATIONS, INGEST_SUMMARY
from hetero_il_ros.app.fleet_ingest import DemonstratorReport, ingest_fleet
from hetero_il_ros.app.settings import IngestSettings
from hetero_il_ros.bag_io.fleet_options import declare_fleet_parameters
from hetero_il_ros.nodes.common import LATCHED, REPLAYED_STREAM, chunk_to_msg, run
from hetero_il_ros.nodes.parameters import declare_settings


class IngestNode(Node):
    def __init__(self) -> None:
        super().__init__("ingest")
        self.settings = declare_settings(self, IngestSettings)
        self.given = declare_fleet_parameters(self)
        self.source_id = self.settings.source_id or self.get_fully_qualified_name()
        self._chunks = self.create_publisher(DemonstrationChunk, FLEET_DEMONSTRATIONS.provided, REPLAYED_STREAM)
        self._summary = self.create_publisher(IngestSummary, INGEST_SUMMARY.provided, LATCHED)
        self.reports: list[IngestReport] = []
        self._stop = threading.Event()
        self.get_logger().info(
            f"reading {self.settings.fleet!r}, publishing on {self._chunks.topic_name} "
            f"and {self._summary.topic_name} as {self.source_id!r}"
        )
        self._worker = threading.Thread(target=self._ingest, name="ingest", daemon=True)
        self._worker.start()

    def _ingest(self) -> None:
        s = self.settings
        only = [d for d in s.demonstrators if d]
        log = self.get_logger()
        ingest_fleet(
            s.fleet, self.given, only, self.source_id, s.chunk_size, log, self._emit, self._reported, self._stop
        )
        if not self._stop.is_set():
            self._publish_summary(finished=True)
            self.get_logger().info("staying up for late subscribers")

    def _emit(self, chunk) -> None:
        self._chunks.publish(chunk_to_msg(chunk))

    def _reported(self, r: DemonstratorReport) -> None:
        self.reports.append(
            IngestReport(
                demonstrator_id=r.demonstrator_id,
                bag_path=r.bag_path,
                status=r.status,
                accepted=r.accepted,
                rejected=r.rejected,
                reasons=r.reasons,
            )
        )
        self._publish_summary(finished=False)

    def _publish_summary(self, finished: bool) -> None:
        msg = IngestSummary(source_id=self.source_id, reports=list(self.reports), finished=finished)
        msg.header.stamp = self.get_clock().now().to_msg()
        self._summary.publish(msg)

    def close(self) -> None:
        self._stop.set()
        self._worker.join(timeout=5)


def main(args: list[str] | None = None) -> int:
    return run(IngestNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
