"""trainer: Stage 2 on the scorer's model — SAC on the learned reward in a gymnasium MuJoCo env.

Waits for the latched scorer/expertise (its model_dir holds the Stage 1 model) and for every
demonstrator that model names, complete, on fleet/demonstrations; then trains in a worker thread
(app/training.py: resume the run in `checkpoint_dir` or start one) and publishes ~/progress after
every iteration, its `phase` saying training, done or failed. After a failure the process exits
with code 1. One trainer per `checkpoint_dir` (a lock file names the holder).
"""

from __future__ import annotations

import math
import time

import torch
from hetero_il_msgs.msg import FleetExpertise, TrainerProgress
from rclpy.node import Node

from hetero_il_ros.app.contracts import SCORER_EXPERTISE, TRAINER_PROGRESS, TrainerPhase
from hetero_il_ros.app.output_folder import take_output_folder
from hetero_il_ros.app.training import Expertise, Report, TrainerSettings, TrainingSession
from hetero_il_ros.nodes.common import FAILED_EXIT_S, LATCHED, REPLAYED_STREAM, run_then_leave_if_busy
from hetero_il_ros.nodes.fleet_input import FleetInput
from hetero_il_ros.nodes.parameters import declare_settings


class TrainerNode(Node):
    def __init__(self) -> None:
        super().__init__("trainer")
        settings = declare_settings(self, TrainerSettings)
        torch.set_num_threads(settings.torch_threads)
        self.session = TrainingSession(settings, self.get_logger(), self._publish)
        self._folder = take_output_folder(settings.checkpoint_dir, "trainer node", "checkpoint_dir")
        self.fleet = FleetInput(self)
        self._failed_at = math.inf
        self.exit_code: int | None = None  # set when the node must exit (nodes/common.run)
        sub = self.create_subscription(FleetExpertise, SCORER_EXPERTISE.used, self._on_expertise, LATCHED)
        # every iteration's report is small and a late subscriber (a plot, the pipeline) wants the whole curve
        self._progress = self.create_publisher(TrainerProgress, TRAINER_PROGRESS.provided, REPLAYED_STREAM)
        self.create_timer(0.5, self._tick)
        self.get_logger().info(
            f"waiting for a model on {sub.topic_name} and its fleet on {self.fleet.topic}; "
            f"progress on {self._progress.topic_name}"
        )

    def _on_expertise(self, msg: FleetExpertise) -> None:
        ids = tuple(d.demonstrator_id for d in msg.demonstrators)
        sizes = tuple(d.num_samples for d in msg.demonstrators)
        reasons = tuple(msg.trust_reasons)
        self.session.offer(Expertise(msg.run_id, msg.alignment, msg.model_dir, ids, sizes, msg.trusted, reasons))

    def _tick(self) -> None:
        if self.session.phase == TrainerPhase.FAILED and time.monotonic() - self._failed_at > FAILED_EXIT_S:
            self.exit_code = 1  # nodes/common.run exits with it
        ids = self.session.wanted()
        if ids is not None and self.fleet.complete(ids):
            self.fleet.started = True
            self.session.start(self.fleet.dataset(ids))

    def _publish(self, report: Report) -> None:
        msg = TrainerProgress(phase=report.phase, iteration=report.iteration, message=report.message)
        msg.eval_return = msg.surrogate_reward = math.nan
        if (r := report.record) is not None:
            msg.env_steps, msg.eval_return, msg.dopt_size = r.env_steps, r.eval_return, r.d_opt_size
            msg.surrogate_reward = math.nan if r.surrogate_reward is None else r.surrogate_reward
            msg.dopt_changes, msg.stable_iterations = r.d_opt_changes or 0, r.stable_streak or 0
            msg.dopt_frozen = bool(r.d_opt_frozen)
        msg.header.stamp = self.get_clock().now().to_msg()
        if report.phase == TrainerPhase.FAILED:
            self._failed_at = time.monotonic()
            self.get_logger().error(report.message)
        else:
            self.get_logger().info(report.message)  # first: a subscriber may stop the node once it has the message
        self._progress.publish(msg)

    def close(self) -> None:
        """Stop after the iteration in progress, waiting a little for it (checkpoints are atomic either way)."""
        if not self.session.stop(wait_s=3):  # else the process leaves at once, and the kernel drops the lock
            self._folder.release()


def main(args: list[str] | None = None) -> int:
    # SB3 cannot be interrupted inside `learn`; the last checkpoint is whole, and a restart resumes from it
    note = "stopped mid-iteration: a restart resumes from the last checkpoint"
    return run_then_leave_if_busy(TrainerNode, lambda node: node.session.running(), args, note)


if __name__ == "__main__":
    raise SystemExit(main())
