"""The QoS profiles keep what their comments promise, on real DDS (one context per node)."""

from __future__ import annotations

import time

from ros_harness import Client, isolate_ros

isolate_ros()

from hetero_il_msgs.msg import IngestSummary  # noqa: E402

from hetero_il_ros.nodes.common import LATCHED, LATCHED_FROM_MANY  # noqa: E402


def test_a_busy_reader_of_a_topic_two_ingests_latch_keeps_both_last_messages():
    # what failed a CI run: two ingests each publish `finished` while the reader is not spinning;
    # a depth-1 reader kept only one of them (5 of 5 trials when measured), so it waited forever
    writers = [Client(f"ingest_{i}") for i in range(2)]
    reader = Client("watcher")
    try:
        pubs = [w.node.create_publisher(IngestSummary, "/fleet/ingest_summary", LATCHED) for w in writers]
        got: list[IngestSummary] = []
        reader.node.create_subscription(IngestSummary, "/fleet/ingest_summary", got.append, LATCHED_FROM_MANY)
        reader.spin_until(lambda: all(p.get_subscription_count() == 1 for p in pubs), what="discovery")
        for i, pub in enumerate(pubs):
            pub.publish(IngestSummary(source_id=f"/ingest_{i}", finished=True))
        time.sleep(0.5)  # both arrive before the reader takes either
        reader.spin_until(lambda: len(got) >= 2, timeout=10, what="both summaries")
        assert sorted(m.source_id for m in got) == ["/ingest_0", "/ingest_1"]
    finally:
        for c in [*writers, reader]:
            c.close()
