"""ingest: reads a fleet's recordings and publishes them, in chunks, for the scorer.

Publishes on /fleet/demonstrations (reliable, transient-local, keep-all: a scorer that starts
after ingest finished still receives every chunk — so this node stays up after publishing) and a
latched /fleet/ingest_summary: per demonstrator, samples accepted and rejected, with reasons.
A damaged or wrong bag is reported and skipped; the other demonstrators still flow. Bags are only
ever opened for reading.
"""

from __future__ import annotations

import threading
import time

import numpy as np
from hetero_il_msgs.msg import DemonstrationChunk, IngestReport, IngestSummary
from rclpy.node import Node

from hetero_il_ros.bag_io.fleet import find_fleet, read_demonstrator
from hetero_il_ros.bag_io.fleet_options import declare_fleet_parameters
from hetero_il_ros.fleet_transport import make_chunks
from hetero_il_ros.nodes.common import LATCHED, REPLAYED_STREAM, chunk_to_msg, declare, run

DEMONSTRATIONS = "/fleet/demonstrations"
SUMMARY = "/fleet/ingest_summary"


class IngestNode(Node):
    def __init__(self) -> None:
        super().__init__("ingest")
        self.fleet = declare(
            self,
            "fleet",
            "",
            "fleet location: a folder with one bag (or sub-folder) per demonstrator, or a fleet.yaml "
            "manifest; the other fleet settings (state_topic, ...) override the manifest's",
        )
        self.source_id = declare(
            self,
            "source_id",
            self.get_fully_qualified_name(),
            "name stamped on every chunk (tell several ingest nodes apart)",
        )
        self.chunk_size = declare(self, "chunk_size", 10_000, "samples per published chunk: bounds memory per message")
        self.given = declare_fleet_parameters(self)
        self.only = declare(self, "demonstrators", [""], "ingest only these demonstrator ids (default: all)")
        if self.chunk_size < 1:
            raise ValueError(f"chunk_size must be >= 1, got {self.chunk_size}")
        self._chunks = self.create_publisher(DemonstrationChunk, DEMONSTRATIONS, REPLAYED_STREAM)
        self._summary = self.create_publisher(IngestSummary, SUMMARY, LATCHED)
        self.reports: list[IngestReport] = []
        self._stop = threading.Event()
        self._worker = threading.Thread(target=self._ingest, name="ingest", daemon=True)
        self._worker.start()

    def _ingest(self) -> None:
        t0 = time.monotonic()
        try:
            fleet = find_fleet(self.fleet, self.given)
            bags = fleet.bags
        except (FileNotFoundError, ValueError) as err:
            self.get_logger().error(f"cannot ingest: {err}")
            self._publish_summary(finished=True)
            return
        wanted = [d for d in self.only if d]
        total = 0
        for i, (demo_id, bag) in enumerate(bags.items()):
            if self._stop.is_set():
                return
            if wanted and demo_id not in wanted:
                continue
            report = IngestReport(demonstrator_id=demo_id, bag_path=", ".join(map(str, bag)))
            rec, skipped = read_demonstrator(fleet, demo_id)
            for s in skipped:
                self.get_logger().error(s.line())
            if rec is None:
                report.status = "failed"
                report.reasons = [s.reason if len(bag) == 1 else f"{s.bag}: {s.reason}" for s in skipped]
                self.reports.append(report)
                self._publish_summary(finished=False)
                continue
            finite = np.isfinite(rec.states).all(axis=1) & np.isfinite(rec.actions).all(axis=1)
            reasons = [f"bag {s.bag} skipped: {s.reason}" for s in skipped] + list(rec.problems)
            if not finite.all():
                bad = np.flatnonzero(~finite)
                reasons.append(
                    f"{len(bad)} samples with NaN/inf rejected (first at sample {bad[0]}, "
                    f"episode {rec.episodes[bad[0]]} step {rec.steps[bad[0]]})"
                )
            keep = np.flatnonzero(finite)
            report.accepted, report.rejected = len(keep), int(rec.rejected + (~finite).sum())
            report.reasons = reasons
            report.status = "failed" if not len(keep) else ("partial" if report.rejected or reasons else "ok")
            if len(keep):
                for chunk in make_chunks(
                    self.source_id,
                    demo_id,
                    str(rec.path),
                    rec.states[keep],
                    rec.actions[keep],
                    rec.episodes[keep],
                    rec.steps[keep],
                    self.chunk_size,
                ):
                    self._chunks.publish(chunk_to_msg(chunk))
                total += len(keep)
            for reason in reasons:
                self.get_logger().warning(f"{demo_id} ({rec.path}): {reason}")
            self.reports.append(report)
            self._publish_summary(finished=False)
            self.get_logger().info(
                f"[{i + 1}/{len(bags)}] {demo_id}: {report.accepted} samples sent, {report.rejected} rejected"
            )
        self._publish_summary(finished=True)
        dt = time.monotonic() - t0
        self.get_logger().info(
            f"ingest finished: {total} samples from {len(self.reports)} bags in {dt:.2f} s "
            f"({total / max(dt, 1e-9):.0f} samples/s); staying up for late subscribers"
        )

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
