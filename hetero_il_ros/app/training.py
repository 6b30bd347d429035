"""A Stage 2 training session without ROS: take the scorer's model, then resume the run in
`checkpoint_dir` or start one, iteration after iteration, reporting each.

A policy is only as good as the Stage 1 result it learned from: when that result failed a trust
check, the session says so when it takes the model, when training starts and when it is done, and
the run's `started_from.json` and the metadata (`stage1`) of every policy it writes, the final one
and each iteration's, carry the verdict.

The trainer node feeds it the expertise and the fleet and publishes what it reports; a test drives
it directly. One model per run: a newer expertise replaces the model until training starts, and is
only reported after that. Every iteration is checkpointed by the core before it is reported.
"""

from __future__ import annotations

import dataclasses
import json
import math
import threading
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hetero_il_ros.app.contracts import DONE_PREFIX, FAILED_PREFIX, Log, TrainerPhase
from hetero_il_ros.app.settings import REGISTERED_TASK, setting, torch_threads, training_precision_setting
from hetero_il_ros.core.atomic import atomic_write_text
from hetero_il_ros.core.dataset import FleetDataset
from hetero_il_ros.core.scoring_model import ScoringModel
from hetero_il_ros.core.stage2 import METHODS, IterationRecord, Stage2Config, Stage2Trainer
from hetero_il_ros.core.stage2.checkpoint import LATEST

POLICY = "policy.safetensors"
SOURCE = "started_from.json"  # in checkpoint_dir: which expertise revision the run was started from
# Oracle methods read ground truth, which no topic carries: they are for offline benchmarks.
DEPLOYABLE = tuple(name for name, config in METHODS.items() if not config.uses_ground_truth)
_S2 = Stage2Config()


@dataclass(frozen=True)
class TrainerSettings:
    env_id: str = setting(
        "Hopper-v5", "gymnasium MuJoCo task the policy is trained in", flag="--env", valid=REGISTERED_TASK
    )
    method: str = setting("scoring_rlpd_bc", "Stage 2 method", choices=DEPLOYABLE)
    checkpoint_dir: str = setting("trainer_output", "checkpoints and final policy; resumed when it has one")
    iterations: int = setting(
        30, "Stage 2 iterations in total (a resumed run counts on)", low=1, flag="--trainer-iterations"
    )
    env_steps: int = setting(_S2.env_steps, "SAC env steps per iteration", low=1)
    f_steps: int = setting(_S2.f_steps, "Adam updates of the reward model f per iteration", low=1)
    f_precision: str = training_precision_setting(_S2.f_precision, "the reward model f")
    eval_episodes: int = setting(_S2.eval_episodes, "evaluation episodes per iteration", low=1)
    seed: int = setting(_S2.seed, "random seed (env, SAC, f updates)", low=0)
    learning_starts: int = setting(_S2.sac.learning_starts, "random warm-up env steps before iteration 1", low=0)
    torch_threads: int = torch_threads()

    def config(self) -> Stage2Config:
        base = METHODS[self.method]
        changes = {
            "env_steps": self.env_steps,
            "f_steps": self.f_steps,
            "f_precision": self.f_precision,
            "eval_episodes": self.eval_episodes,
        }
        sac = dataclasses.replace(base.sac, learning_starts=self.learning_starts)
        return dataclasses.replace(base, **changes, seed=self.seed, sac=sac)


@dataclass(frozen=True)
class Expertise:
    """What the session needs of a FleetExpertise."""

    run_id: str
    alignment: str
    model_dir: str
    ids: tuple[str, ...]
    num_samples: tuple[int, ...]
    trusted: bool
    trust_reasons: tuple[str, ...]  # empty when trusted

    def source(self) -> dict:
        """What `started_from.json` and the metadata of every policy the run writes record of it."""
        return {
            "run_id": self.run_id,
            "alignment": self.alignment,
            "model_dir": self.model_dir,
            "trusted": self.trusted,
            "trust_reasons": list(self.trust_reasons),
        }


def untrusted_note(source: dict) -> str:
    """'' for a trusted Stage 1 result (or a run that predates the verdict), else what to tell the user."""
    if source.get("trusted", True):
        return ""
    return (
        f"the Stage 1 result {source['run_id']} it learns from is UNTRUSTED "
        f"({'; '.join(source.get('trust_reasons', []))}): D_opt and the reward are drawn from scores the fit "
        "cannot support, so check the policy against known-good episodes before using it"
    )


@dataclass(frozen=True)
class Report:
    """One progress report: an iteration (`record`) or a failure (`record` None)."""

    phase: TrainerPhase
    message: str
    record: IterationRecord | None = None
    iteration: int = 0


class TrainingSession:
    def __init__(self, settings: TrainerSettings, log: Log, report: Callable[[Report], None]) -> None:
        self.settings, self.log, self.report = settings, log, report
        self.config = settings.config()
        self.checkpoint_dir = Path(settings.checkpoint_dir)
        self.phase = TrainerPhase.WAITING
        self.expertise: Expertise | None = None
        self.model: ScoringModel | None = None
        self.meta: dict = {}
        self._stop = threading.Event()
        self._worker: threading.Thread | None = None

    def offer(self, e: Expertise) -> None:
        """A (new) expertise: its model is taken if training has not started and the model is the one named."""
        if self.expertise is not None and e.run_id == self.expertise.run_id:
            return
        if self.phase != TrainerPhase.WAITING:
            self.log.warning(
                f"expertise {e.run_id} (alignment {e.alignment}) arrived after training started from "
                f"{self.expertise.run_id}: this run keeps its model; start a trainer on a new checkpoint_dir to use it"
            )
            return
        try:
            model, meta = ScoringModel.load(e.model_dir)
            saved = f"{meta['run_id']}-r{meta['revision']}" if "revision" in meta else e.run_id
            if meta["demonstrators"] != list(e.ids) or len(meta["alpha"]) != len(e.ids) or "alpha_prime" not in meta:
                raise ValueError(f"its model.json does not describe a Stage 1 model of {list(e.ids)}")
        except (FileNotFoundError, KeyError, ValueError, RuntimeError) as err:  # RuntimeError: weights do not fit
            self.log.error(f"expertise {e.run_id}: cannot use the model in {e.model_dir}: {err}")
            return
        if saved != e.run_id:  # the scorer has already overwritten model_dir with a newer revision
            self.log.info(f"expertise {e.run_id} is stale ({e.model_dir} holds {saved}); waiting")
            return
        replaced = f", replacing {self.expertise.run_id}" if self.expertise is not None else ""
        self.expertise, self.model, self.meta = e, model, meta
        self.log.info(f"model of expertise {e.run_id} (alignment {e.alignment}){replaced}")
        if note := untrusted_note(e.source()):
            self.log.warning(note)

    def wanted(self) -> Sequence[str] | None:
        """The demonstrators to wait for, in the model's order; None until there is a model and while training."""
        return self.meta["demonstrators"] if self.phase == TrainerPhase.WAITING and self.expertise else None

    def start(self, dataset: FleetDataset) -> None:
        """Train on `dataset` (the wanted demonstrators, complete) in a thread of its own."""
        expected = list(self.expertise.num_samples)
        if dataset.sizes.tolist() != expected:
            self._fail(f"the fleet received has {dataset.sizes.tolist()} samples, the expertise scored {expected}", 0)
            return
        self.phase = TrainerPhase.TRAINING
        self._worker = threading.Thread(target=self.run, args=(dataset,), name="stage2", daemon=True)
        self._worker.start()

    def trainer(self, dataset: FleetDataset) -> Stage2Trainer:
        """Resume the run in checkpoint_dir if there is one, else start one from the model."""
        if (self.checkpoint_dir / LATEST).is_file():
            trainer = Stage2Trainer.resume(self.checkpoint_dir, dataset)
            self.log.info(f"resuming {self.checkpoint_dir} after iteration {trainer.iteration}")
            wanted = dataclasses.replace(self.config, alpha_prime=trainer.config.alpha_prime)
            if trainer.env_id != self.settings.env_id or trainer.config != wanted:
                self.log.warning(
                    f"the checkpoint's env ({trainer.env_id}) and configuration differ from the parameters: "
                    "continuing with the checkpoint's"
                )
            if trainer.stage1 is None:  # a run the core checkpointed without a session
                trainer.stage1 = self.source()
            started_from = trainer.stage1["run_id"]
            if started_from != self.expertise.run_id:
                self.log.warning(
                    f"the run was started from expertise {started_from}, the scorer now publishes "
                    f"{self.expertise.run_id}: continuing the run; use a new checkpoint_dir to train on it"
                )
            return trainer
        self.checkpoint_dir.mkdir(parents=True, exist_ok=True)
        atomic_write_text(self.checkpoint_dir / SOURCE, json.dumps(self.expertise.source(), indent=2))
        if note := untrusted_note(self.expertise.source()):
            self.log.warning(f"Stage 2 starts, but {note}")
        config = dataclasses.replace(self.config, alpha_prime=self.meta["alpha_prime"])
        env_id = self.settings.env_id
        self.log.info(f"Stage 2 ({env_id}) starts on {dataset.num_samples} samples of {len(dataset)} demonstrators")
        alpha = np.asarray(self.meta["alpha"])
        return Stage2Trainer(
            env_id,
            dataset,
            config,
            model=self.model,
            alpha=alpha,
            checkpoint_dir=self.checkpoint_dir,
            stage1=self.expertise.source(),
        )

    def run(self, dataset: FleetDataset) -> None:
        """Iterate to `iterations` (or a stop), reporting each; the final policy goes to checkpoint_dir/POLICY."""
        trainer, total = None, self.settings.iterations
        try:
            trainer = self.trainer(dataset)
            while trainer.iteration < total and not self._stop.is_set():
                # an iteration runs for minutes and a stop waits for it: say when one is under way
                self.log.info(f"iteration {trainer.iteration + 1}/{total} under way")
                record = trainer.step()  # checkpointed before it returns
                if trainer.iteration < total:
                    self.report(Report(TrainerPhase.TRAINING, self.describe(record), record, record.iteration))
            if trainer.iteration >= total:
                path, source = self.checkpoint_dir / POLICY, trainer.stage1
                trainer.policy().save(path)
                self.phase = TrainerPhase.DONE
                last = trainer.log[-1]
                message = f"{DONE_PREFIX}{self.describe(last)}; final policy {path}"
                if note := untrusted_note(source):
                    message += f"; {note}"
                self.report(Report(TrainerPhase.DONE, message, last, last.iteration))
        except Exception as err:  # the thread's boundary: a failure is reported, never lost with the thread
            self.log.error(f"Stage 2 failed:\n{traceback.format_exc()}")
            self._fail(f"{type(err).__name__}: {err}", trainer.iteration if trainer is not None else 0)

    def source(self) -> dict:
        """The Stage 1 result this run learns from: as `started_from.json` recorded it, else (a run the
        core wrote without this session) the expertise taken now."""
        path = self.checkpoint_dir / SOURCE
        return json.loads(path.read_text()) if path.is_file() else self.expertise.source()

    def describe(self, r: IterationRecord) -> str:
        d_opt = f"D_opt {r.d_opt_size}"
        if r.d_opt_frozen:
            d_opt += " (frozen)"
        elif r.d_opt_changes is not None:
            d_opt += f" ({r.d_opt_changes} changed, stable {r.stable_streak})"
        return (
            f"iteration {r.iteration}/{self.settings.iterations}: return {r.eval_return:.1f} ± "
            f"{r.eval_return_std:.1f}, {d_opt}, {r.env_steps} env steps, {r.timing.get('wall_s', math.nan):.1f} s"
        )

    def _fail(self, reason: str, iteration: int) -> None:
        self.phase = TrainerPhase.FAILED
        self.report(Report(TrainerPhase.FAILED, f"{FAILED_PREFIX}{reason}", None, iteration))

    def stop(self, wait_s: float) -> bool:
        """Stop after the iteration in progress, waiting up to `wait_s`; True if it is still running."""
        self._stop.set()
        if self._worker is not None:
            self._worker.join(timeout=wait_s)
        return self.running()

    def running(self) -> bool:
        return self._worker is not None and self._worker.is_alive()
