"""trainer: Stage 2 on the scorer's model — SAC on the learned reward in a gymnasium MuJoCo env.

Waits for the latched /scorer/expertise (its model_dir holds the Stage 1 model) and for every
demonstrator that model names, complete, on /fleet/demonstrations; then trains in a worker thread
(the executor only adapts messages) and publishes /trainer/progress after every iteration. Every
iteration is checkpointed into `checkpoint_dir` (one trainer per folder: a lock file names the
holder); started again on the same folder, the node resumes from the last checkpoint instead of
starting over. A failure is a progress message starting with FAILED, logged, and the process then
exits with code 1. The final policy goes to
`checkpoint_dir/policy.safetensors`. A new expertise revision (an alignment flip) replaces the model
until training starts; after that it is reported and left alone: a run trains on one model.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import threading
import time
import traceback
from pathlib import Path

import numpy as np
import rclpy.logging
import torch
from hetero_il_msgs.msg import FleetExpertise, TrainerProgress
from rclpy.node import Node

from hetero_il_ros.core.atomic import atomic_write_text
from hetero_il_ros.core.dataset import FleetDataset
from hetero_il_ros.core.folder_lock import FolderLock
from hetero_il_ros.core.scoring_model import ScoringModel
from hetero_il_ros.core.stage2 import METHODS, IterationRecord, Stage2Config, Stage2Trainer
from hetero_il_ros.core.stage2.checkpoint import LATEST
from hetero_il_ros.nodes.common import FAILED_EXIT_S, LATCHED, REPLAYED_STREAM, declare, run
from hetero_il_ros.nodes.fleet_input import FleetInput
from hetero_il_ros.nodes.scorer import EXPERTISE_TOPIC

PROGRESS_TOPIC = "/trainer/progress"
FAILED = "failed: "  # prefix of the progress message that reports a failure (nothing follows it)
DONE = "done: "  # prefix of the last iteration's message, once the final policy is saved
POLICY = "policy.safetensors"
SOURCE = "started_from.json"  # in checkpoint_dir: which expertise revision the run was started from
# Oracle methods read ground truth, which no topic carries: they are for offline benchmarks.
DEPLOYABLE = [name for name, config in METHODS.items() if not config.uses_ground_truth]


class TrainerNode(Node):
    def __init__(self) -> None:
        super().__init__("trainer")
        d = Stage2Config()
        self.env_id = declare(self, "env_id", "Hopper-v5", "gymnasium MuJoCo task the policy is trained in")
        method = declare(self, "method", "scoring", f"Stage 2 method: {' | '.join(DEPLOYABLE)}")
        self.checkpoint_dir = Path(
            declare(self, "checkpoint_dir", "trainer_output", "checkpoints and final policy; resumed when it has one")
        )
        self.iterations = declare(self, "iterations", 30, "Stage 2 iterations in total (a resumed run counts on)")
        changes = {
            "env_steps": declare(self, "env_steps", d.env_steps, "SAC env steps per iteration"),
            "f_steps": declare(self, "f_steps", d.f_steps, "Adam updates of the reward model f per iteration"),
            "eval_episodes": declare(self, "eval_episodes", d.eval_episodes, "evaluation episodes per iteration"),
            "seed": declare(self, "seed", d.seed, "random seed (env, SAC, f updates)"),
        }
        learning_starts = declare(
            self, "learning_starts", d.sac.learning_starts, "random warm-up env steps before the first iteration"
        )
        torch.set_num_threads(declare(self, "torch_threads", 1, "torch threads for training (2 cores here: 1)"))
        if method not in DEPLOYABLE:
            raise ValueError(f"method must be one of {DEPLOYABLE}, got {method!r}")
        if self.iterations < 1:
            raise ValueError(f"iterations must be >= 1, got {self.iterations}")
        base = METHODS[method]
        self.config = dataclasses.replace(
            base, **changes, sac=dataclasses.replace(base.sac, learning_starts=learning_starts)
        )
        self._folder = FolderLock(self.checkpoint_dir, "trainer node").acquire()  # one writer per checkpoint folder
        self.fleet = FleetInput(self)
        self.expertise: FleetExpertise | None = None
        self.model: ScoringModel | None = None
        self.meta: dict = {}
        self.phase = "waiting"  # waiting | training | done | failed
        self._stop = threading.Event()
        self._worker: threading.Thread | None = None
        self._failed_at = math.inf
        self.exit_code: int | None = None  # set when the node must exit (nodes/common.run)
        self.create_subscription(FleetExpertise, EXPERTISE_TOPIC, self._on_expertise, LATCHED)
        # every iteration's report is small and a late subscriber (a plot, the pipeline) wants the whole curve
        self._progress = self.create_publisher(TrainerProgress, PROGRESS_TOPIC, REPLAYED_STREAM)
        self.create_timer(0.5, self._tick)

    # -- input -----------------------------------------------------------------------------------
    def _on_expertise(self, msg: FleetExpertise) -> None:
        if self.expertise is not None and msg.run_id == self.expertise.run_id:
            return
        if self.phase != "waiting":
            self.get_logger().warning(
                f"expertise {msg.run_id} (alignment {msg.alignment}) arrived after training started from "
                f"{self.expertise.run_id}: this run keeps its model; start a trainer on a new checkpoint_dir to use it"
            )
            return
        try:
            model, meta = ScoringModel.load(msg.model_dir)
            saved = f"{meta['run_id']}-r{meta['revision']}" if "revision" in meta else msg.run_id
            ids = [d.demonstrator_id for d in msg.demonstrators]
            if meta["demonstrators"] != ids or len(meta["alpha"]) != len(ids) or "alpha_prime" not in meta:
                raise ValueError(f"its model.json does not describe a Stage 1 model of {ids}")
        except (FileNotFoundError, KeyError, ValueError, RuntimeError) as err:  # RuntimeError: weights do not fit
            self.get_logger().error(f"expertise {msg.run_id}: cannot use the model in {msg.model_dir}: {err}")
            return
        if saved != msg.run_id:  # the scorer has already overwritten model_dir with a newer revision
            self.get_logger().info(f"expertise {msg.run_id} is stale ({msg.model_dir} holds {saved}); waiting")
            return
        replaced = f", replacing {self.expertise.run_id}" if self.expertise is not None else ""
        self.expertise, self.model, self.meta = msg, model, meta
        self.get_logger().info(f"model of expertise {msg.run_id} (alignment {msg.alignment}){replaced}")

    def _tick(self) -> None:
        if self.phase == "failed" and time.monotonic() - self._failed_at > FAILED_EXIT_S:
            self.exit_code = 1  # nodes/common.run exits with it
        if self.phase != "waiting" or self.expertise is None:
            return
        ids = self.meta["demonstrators"]
        if not self.fleet.complete(ids):
            return
        dataset = self.fleet.dataset(ids)
        expected = [d.num_samples for d in self.expertise.demonstrators]
        if dataset.sizes.tolist() != expected:
            self._fail(f"the fleet received has {dataset.sizes.tolist()} samples, the expertise scored {expected}")
            return
        self.fleet.started = True
        self.phase = "training"
        self._worker = threading.Thread(target=self._train, args=(dataset,), name="stage2", daemon=True)
        self._worker.start()

    # -- training --------------------------------------------------------------------------------
    def _trainer(self, dataset: FleetDataset) -> Stage2Trainer:
        """Resume the run in checkpoint_dir if there is one, else start one from the model."""
        log = self.get_logger()
        if (self.checkpoint_dir / LATEST).is_file():
            trainer = Stage2Trainer.resume(self.checkpoint_dir, dataset)
            log.info(f"resuming {self.checkpoint_dir} after iteration {trainer.iteration}")
            wanted = dataclasses.replace(self.config, alpha_prime=trainer.config.alpha_prime)
            if trainer.env_id != self.env_id or trainer.config != wanted:
                log.warning(
                    f"the checkpoint's env ({trainer.env_id}) and configuration differ from the parameters: "
                    "continuing with the checkpoint's"
                )
            source = self.checkpoint_dir / SOURCE  # absent in a run the core wrote without this node
            started_from = json.loads(source.read_text())["run_id"] if source.is_file() else self.expertise.run_id
            if started_from != self.expertise.run_id:
                log.warning(
                    f"the run was started from expertise {started_from}, the scorer now publishes "
                    f"{self.expertise.run_id}: continuing the run; use a new checkpoint_dir to train on it"
                )
            return trainer
        self.checkpoint_dir.mkdir(parents=True, exist_ok=True)
        e = self.expertise
        source = {"run_id": e.run_id, "alignment": e.alignment, "model_dir": e.model_dir}
        atomic_write_text(self.checkpoint_dir / SOURCE, json.dumps(source, indent=2))
        config = dataclasses.replace(self.config, alpha_prime=self.meta["alpha_prime"])
        log.info(f"Stage 2 ({self.env_id}) starts on {dataset.num_samples} samples of {len(dataset)} demonstrators")
        return Stage2Trainer(
            self.env_id,
            dataset,
            config,
            model=self.model,
            alpha=np.asarray(self.meta["alpha"]),
            checkpoint_dir=self.checkpoint_dir,
        )

    def _train(self, dataset: FleetDataset) -> None:
        trainer = None
        try:
            trainer = self._trainer(dataset)
            while trainer.iteration < self.iterations and not self._stop.is_set():
                record = trainer.step()  # checkpointed before it returns
                if trainer.iteration < self.iterations:
                    self._publish(record, self._describe(record))
            if trainer.iteration >= self.iterations:
                path = self.checkpoint_dir / POLICY
                trainer.policy().save(path)
                self.phase = "done"
                self._publish(trainer.log[-1], f"{DONE}{self._describe(trainer.log[-1])}; final policy {path}")
        except Exception as err:  # the thread's boundary: a failure is reported, never lost with the thread
            self.get_logger().error(f"Stage 2 failed:\n{traceback.format_exc()}")
            self._fail(f"{type(err).__name__}: {err}", trainer.iteration if trainer is not None else 0)

    def _describe(self, r: IterationRecord) -> str:
        d_opt = f"D_opt {r.d_opt_size}"
        if r.d_opt_frozen:
            d_opt += " (frozen)"
        elif r.d_opt_changes is not None:
            d_opt += f" ({r.d_opt_changes} changed, stable {r.stable_streak})"
        return (
            f"iteration {r.iteration}/{self.iterations}: return {r.eval_return:.1f} ± {r.eval_return_std:.1f}, "
            f"{d_opt}, {r.env_steps} env steps, {r.timing.get('wall_s', math.nan):.1f} s"
        )

    def _publish(self, r: IterationRecord, message: str) -> None:
        msg = TrainerProgress(
            iteration=r.iteration,
            env_steps=r.env_steps,
            eval_return=r.eval_return,
            surrogate_reward=math.nan if r.surrogate_reward is None else r.surrogate_reward,
            dopt_size=r.d_opt_size,
            dopt_changes=r.d_opt_changes or 0,
            stable_iterations=r.stable_streak or 0,
            early_stopped=bool(r.d_opt_frozen),
            message=message,
        )
        msg.header.stamp = self.get_clock().now().to_msg()
        self.get_logger().info(message)  # first: a subscriber may stop the node as soon as it has the message
        self._progress.publish(msg)

    def _fail(self, reason: str, iteration: int = 0) -> None:
        """Report the failure on the progress topic and the log; the node exits FAILED_EXIT_S later."""
        self.phase = "failed"
        self._failed_at = time.monotonic()
        msg = TrainerProgress(iteration=iteration, eval_return=math.nan, surrogate_reward=math.nan)
        msg.message = f"{FAILED}{reason}"
        msg.header.stamp = self.get_clock().now().to_msg()
        self.get_logger().error(msg.message)
        self._progress.publish(msg)

    def close(self) -> None:
        """Stop after the iteration in progress, waiting a little for it (checkpoints are atomic either way)."""
        self._stop.set()
        if self._worker is not None:
            self._worker.join(timeout=3)
        if not self.mid_iteration():  # else the process leaves at once, and the kernel drops the lock
            self._folder.release()

    def mid_iteration(self) -> bool:
        return self._worker is not None and self._worker.is_alive()


def main(args: list[str] | None = None) -> int:
    nodes: list[TrainerNode] = []

    def make() -> TrainerNode:
        nodes.append(TrainerNode())
        return nodes[-1]

    code = run(make, args)
    if nodes and nodes[0].mid_iteration():
        # SB3 cannot be interrupted inside `learn`, and finalising the interpreter under a running torch
        # thread aborts (SIGABRT); the last checkpoint is whole, so leave at once and let resume redo it.
        rclpy.logging.get_logger("trainer").info("stopped mid-iteration: a restart resumes from the last checkpoint")
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    return code


if __name__ == "__main__":
    raise SystemExit(main())
