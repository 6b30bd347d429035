"""Names follow the node's namespace: two ingest/scorer pairs side by side on one domain, each on its own fleet."""

from __future__ import annotations

import pytest
from ros_harness import Client, isolate_ros

from hetero_il_ros.pipeline import NodeProcess

isolate_ros()

from hetero_il_msgs.msg import FleetExpertise  # noqa: E402
from test_nodes import FAST, Watch, local_checksum, write_fleet  # noqa: E402

from hetero_il_ros.app.contracts import FLEET_DEMONSTRATIONS, SCORER_EXPERTISE  # noqa: E402
from hetero_il_ros.nodes.common import LATCHED  # noqa: E402

FLEETS = {"/a": ([0.15, 0.5, 0.85], 1000, 0), "/b": ([0.8, 0.3, 0.6], 700, 1)}  # alphas, samples, seed


@pytest.fixture
def client():
    c = Client()
    yield c
    c.close()


def test_two_scorer_ingest_pairs_in_two_namespaces_each_score_their_own_fleet(tmp_path, client):
    started, datasets, expertise = [], {}, {}
    try:
        for ns, (alphas, samples, seed) in FLEETS.items():
            fleet = tmp_path / ns.strip("/") / "fleet"
            datasets[ns], _ = write_fleet(fleet, alphas, samples=samples, seed=seed)
            expertise[ns] = Watch(client, FleetExpertise, SCORER_EXPERTISE.at(ns), LATCHED)
            out = tmp_path / ns.strip("/") / "scorer"
            scorer = {**FAST, "output_dir": out, "wait_for_verdict": False}
            started.append(NodeProcess("ingest", {"fleet": fleet}, tmp_path, namespace=ns))
            started.append(NodeProcess("scorer", scorer, tmp_path, namespace=ns))
        client.spin_until(lambda: all(w.last for w in expertise.values()), what="both namespaces' expertise")
        for ns, watch in expertise.items():
            msg, dataset = watch.last, datasets[ns]
            assert msg.run_id.startswith(local_checksum(dataset))  # its own fleet's samples, none of the other's
            assert [d.num_samples for d in msg.demonstrators] == dataset.sizes.tolist()
        topics = {name for name, _ in client.node.get_topic_names_and_types()}
        for ns in FLEETS:
            assert {SCORER_EXPERTISE.at(ns), FLEET_DEMONSTRATIONS.at(ns), f"{ns}/scorer/status"} <= topics
        assert SCORER_EXPERTISE.at() not in topics and FLEET_DEMONSTRATIONS.at() not in topics  # nothing at the root
        assert "waiting for the fleet (chunks on /a/fleet/demonstrations)" in started[1].output()
    finally:
        for p in started:
            p.stop()
            print(f"--- {p.name} (exit {p.proc.returncode}) ---\n{p.tail(20)}")
