"""scorer: Stage 1 on a fleet, as a ROS node; the session itself is app/scoring.py.

Publishes ~/status (phase, model, restart or fold k of R, epoch, dispersion, ETA), ~/expertise (latched) and
~/scores (score chunks, replayed to late subscribers); serves ~/alignment_query,
~/alignment_verdict and ~/get_scores (names: app/contracts.py). The fleet comes from ingest nodes
on fleet/demonstrations or, with `fleet` set, is read here through the same code (nodes/fleet_input.py).
A failure is published with its reason and the process exits with code 1. SIGTERM/SIGINT stops
training at the next epoch and the process exits 0.
"""

from __future__ import annotations

import time

import torch
from hetero_il_msgs.msg import FleetExpertise, ScoreChunk, ScorerStatus
from hetero_il_msgs.srv import GetAlignmentQuery, GetScores, SubmitAlignmentVerdict
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.node import Node

from hetero_il_ros.app import contracts as names
from hetero_il_ros.app.contracts import ScorerPhase
from hetero_il_ros.app.scoring import Results, ScoringSession
from hetero_il_ros.app.settings import ScorerSettings, Stage1Settings, ViewerSettings
from hetero_il_ros.bag_io.fleet_options import declare_fleet_parameters
from hetero_il_ros.nodes.common import (
    FAILED_EXIT_S,
    LATCHED,
    REPLAYED_STREAM,
    STATUS,
    f32,
    off_the_executor,
    run_then_leave_if_busy,
)
from hetero_il_ros.nodes.fleet_input import fleet_source
from hetero_il_ros.nodes.parameters import declare_settings
from hetero_il_ros.nodes.scorer_messages import alignment_samples, expertise_msg, score_chunks, status_msg


class ScorerNode(Node):
    def __init__(self) -> None:
        super().__init__("scorer")
        settings = declare_settings(self, ScorerSettings)
        config = declare_settings(self, Stage1Settings).config()
        torch.set_num_threads(settings.torch_threads)
        viewer = declare_settings(self, ViewerSettings)
        given = declare_fleet_parameters(self) if settings.fleet else {}
        # the session takes output_dir first: a folder refused (in the fleet, in use) leaves the fleet unread
        self.session = ScoringSession(settings, config, self.get_logger(), self._publish_results, viewer, given)
        try:
            self.fleet = fleet_source(self, settings.fleet, given)
        except BaseException:
            self.session.close()  # gives output_dir back
            raise
        # The first optimiser pulls in torch._dynamo and sympy (~1 s of imports holding the GIL):
        # do it now, not in the training thread, where it stalled service calls by up to 180 ms.
        torch.optim.Adam([torch.zeros(1, requires_grad=True)])
        self.exit_code: int | None = None  # set when the node must exit (nodes/common.run)
        self._status = self.create_publisher(ScorerStatus, names.SCORER_STATUS.provided, STATUS)
        self._expertise = self.create_publisher(FleetExpertise, names.SCORER_EXPERTISE.provided, LATCHED)
        self._scores = self.create_publisher(ScoreChunk, names.SCORER_SCORES.provided, REPLAYED_STREAM)
        self.create_service(GetAlignmentQuery, names.ALIGNMENT_QUERY.provided, self._on_query)
        # applying a verdict can train f for seconds (bench/verdict_latency.py): its callback awaits that
        # off the executor, in a group of its own (a second verdict meanwhile is answered at once, refused)
        self.create_service(
            SubmitAlignmentVerdict,
            names.ALIGNMENT_VERDICT.provided,
            self._on_verdict,
            callback_group=ReentrantCallbackGroup(),
        )
        self.create_service(GetScores, names.GET_SCORES.provided, self._on_get_scores)
        self.create_timer(0.5, self._tick)
        self.get_logger().info(
            f"waiting for the fleet ({self.fleet.describe()}); results on {self._expertise.topic_name}"
        )

    def _tick(self) -> None:
        self.session.tick(self.fleet)
        self.fleet.started = self.session.phase != ScorerPhase.WAITING
        if self.session.phase == ScorerPhase.FAILED and time.monotonic() - self.session.failed_at > FAILED_EXIT_S:
            self.exit_code = 1
        msg = status_msg(self.session)
        msg.header.stamp = self.get_clock().now().to_msg()
        self._status.publish(msg)

    def _publish_results(self, out: Results) -> None:
        msg = expertise_msg(out)
        msg.header.stamp = self.get_clock().now().to_msg()
        self._expertise.publish(msg)
        for chunk in score_chunks(out, self.session.settings.score_chunk_size):
            chunk.header.stamp = msg.header.stamp
            self._scores.publish(chunk)

    def _on_query(self, request: GetAlignmentQuery.Request, response: GetAlignmentQuery.Response):
        a = self.session.query(request.n)
        response.ok, response.message, response.query_id = a.ok, a.message, a.query_id
        response.samples = alignment_samples(a.queries)
        return response

    async def _on_verdict(self, request: SubmitAlignmentVerdict.Request, response: SubmitAlignmentVerdict.Response):
        answers = list(request.label_correct)
        a = await off_the_executor(self.session.verdict, request.query_id, answers, request.override)
        response.accepted, response.flipped, response.message = a.ok, a.flipped, a.message
        return response

    def _on_get_scores(self, request: GetScores.Request, response: GetScores.Response):
        a = self.session.scores(request.demonstrator_id, request.start, request.stop)
        response.ok, response.message = a.ok, a.message
        if a.scores is not None:
            response.scores = f32(a.scores)
        return response

    def close(self) -> None:
        self.fleet.close()
        self.session.close()


def main(args: list[str] | None = None) -> int:
    # an epoch longer than STOP_JOIN_S may still run after the stop
    return run_then_leave_if_busy(ScorerNode, lambda node: node.session.training(), args)


if __name__ == "__main__":
    raise SystemExit(main())
