"""oracle: answers the scorer's alignment queries from a fleet's ground truth.

It plays the careful human expert so the pipeline runs unattended (demo, tests): when the scorer
waits for a verdict it fetches the query, looks each sample up in the fleet's labels (the
`oracle_labels` folder, or the evaluation topic of bags in our schema), and says whether the
predicted label is right. It reads the fleet with the same settings as ingest (the same fleet
parameters), and checks that each queried state/action is the one in its bag, so a misindexed
query is caught instead of answered. A fleet without labels is logged as such; the node then
answers nothing (the scorer's verdict timeout applies) instead of failing.
"""

from __future__ import annotations

import numpy as np
from hetero_il_msgs.msg import ScorerStatus
from hetero_il_msgs.srv import GetAlignmentQuery, SubmitAlignmentVerdict
from rclpy.node import Node

from hetero_il_ros.app.contracts import ALIGNMENT_QUERY, ALIGNMENT_VERDICT, SCORER_STATUS, ScorerPhase
from hetero_il_ros.app.settings import OracleSettings
from hetero_il_ros.bag_io.fleet import dataset_of, load_ground_truth, read_fleet
from hetero_il_ros.bag_io.fleet_options import declare_fleet_parameters
from hetero_il_ros.bag_io.reader import BagReadError
from hetero_il_ros.core.alignment import AlignmentQuery, GroundTruthOracle
from hetero_il_ros.core.errors import FleetError
from hetero_il_ros.nodes.common import STATUS, run
from hetero_il_ros.nodes.parameters import declare_settings


class OracleNode(Node):
    def __init__(self) -> None:
        super().__init__("oracle")
        settings = declare_settings(self, OracleSettings)
        fleet, self.n = settings.fleet, settings.n
        given = declare_fleet_parameters(self)
        self.oracle: GroundTruthOracle | None = None
        try:
            read = read_fleet(fleet, given)
            for skipped in read.skipped:
                self.get_logger().warning(skipped.line())
            self.dataset = dataset_of(read)
            self.oracle = GroundTruthOracle(self.dataset, load_ground_truth(read.fleet, read.recordings))
        except (BagReadError, FleetError, ValueError, OSError) as err:
            self.get_logger().error(f"no ground truth to answer alignment queries from, answering none: {err}")
        self.answered = 0
        self._busy = False
        self._query = self.create_client(GetAlignmentQuery, ALIGNMENT_QUERY.used)
        self._verdict = self.create_client(SubmitAlignmentVerdict, ALIGNMENT_VERDICT.used)
        sub = self.create_subscription(ScorerStatus, SCORER_STATUS.used, self._on_status, STATUS)
        self.get_logger().info(
            f"waiting on {sub.topic_name} for a scorer awaiting a verdict, to answer {self._query.srv_name}"
        )

    def _on_status(self, status: ScorerStatus) -> None:
        if self.oracle is None or status.phase != ScorerPhase.AWAITING_VERDICT or self._busy:
            return
        if not self._query.service_is_ready():
            return
        self._busy = True
        self._query.call_async(GetAlignmentQuery.Request(n=self.n)).add_done_callback(self._on_query)

    def _on_query(self, future) -> None:
        response = future.result()
        if response is None or not response.ok:
            self.get_logger().warning(f"no query: {response.message if response else 'service call failed'}")
            self._busy = False
            return
        queries = []
        for s in response.samples:
            d = self.dataset.demonstrations[self.dataset.index_of(s.demonstrator_id)]
            if s.index >= len(d) or not np.allclose(d.states[s.index], np.asarray(s.state), atol=1e-6):
                self.get_logger().error(
                    f"query sample {s.demonstrator_id}[{s.index}] is not in the fleet I know: "
                    "is this oracle reading the same bags as ingest?"
                )
                self._busy = False
                return
            queries.append(
                AlignmentQuery(
                    s.demonstrator_id, s.index, np.asarray(s.state), np.asarray(s.action), s.score, s.predicted_optimal
                )
            )
        answers = self.oracle(queries)
        request = SubmitAlignmentVerdict.Request(query_id=response.query_id, label_correct=answers)
        self._verdict.call_async(request).add_done_callback(self._on_verdict)

    def _on_verdict(self, future) -> None:
        response = future.result()
        self.answered += 1
        self.get_logger().info(f"verdict sent: {response.message if response else 'service call failed'}")
        self._busy = False


def main(args: list[str] | None = None) -> int:
    return run(OracleNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
