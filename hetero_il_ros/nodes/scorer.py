"""scorer: accumulates the fleet's demonstrations, runs Stage 1 in a worker thread, serves alignment.

Topics: /scorer/status (phase, restart k of R, epoch, dispersion, ETA), /scorer/expertise
(latched), /scorer/scores (score chunks, replayed to late subscribers). Services:
/scorer/alignment_query, /scorer/alignment_verdict, /scorer/get_scores. The executor thread only
adapts messages; training runs in its own thread, so services answer while EM trains.
Results go to `output_dir` (model/, scores.npz, expertise.json, trust.json); finished EM restarts are kept in
`output_dir/restarts`, so a restarted scorer with the same inputs resumes instead of retraining.
`output_dir` takes one scorer at a time (a lock file names the holder).

Failures are never silent: any exception in the training thread sets phase `failed` with the
reason, publishes and logs it, and the process exits with code 1. Demonstrators that cannot be
scored (fewer than `min_samples` usable samples, e.g. all NaN, or other dims than the fleet's) are
skipped with a warning; fewer than 2 left is a failure. SIGTERM/SIGINT stops training at the next
epoch and the process exits 0.

Alignment: one verdict per fit; a later one must set `override` (it is logged as a warning). A
query asks for at most MAX_QUERY_SAMPLES samples, expires after `query_ttl_s`, and at most
`max_open_queries` are kept (the oldest is dropped first); an answered, expired or dropped id is
told so.
"""

from __future__ import annotations

import math
import os
import sys
import threading
import time
import traceback
import uuid
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from hetero_il_msgs.msg import (
    AlignmentSample,
    DemonstratorExpertise,
    FleetExpertise,
    ScoreChunk,
    ScorerStatus,
)
from hetero_il_msgs.srv import GetAlignmentQuery, GetScores, SubmitAlignmentVerdict
from rclpy.node import Node

from hetero_il_ros.core.alignment import MAX_QUERY_SAMPLES, AlignmentOutcome, AlignmentQuery, decide
from hetero_il_ros.core.dataset import FleetDataset
from hetero_il_ros.core.em import Stage1Config, Stage1Progress, Stage1Result, fit_stage1
from hetero_il_ros.core.errors import FleetError, NotIdentifiableError
from hetero_il_ros.core.folder_lock import FolderLock
from hetero_il_ros.core.screening import screen_demonstrators
from hetero_il_ros.core.trust import LEVEL, Trust, assess
from hetero_il_ros.nodes.common import FAILED_EXIT_S, LATCHED, REPLAYED_STREAM, STATUS, declare, f32, run
from hetero_il_ros.nodes.fleet_input import FleetInput
from hetero_il_ros.run_output import save_run
from hetero_il_ros.tables import verdict_line
from hetero_il_ros.viewer import SETTINGS as VIEWER_SETTINGS
from hetero_il_ros.viewer import FleetView, RerunViewer, ViewerError, open_viewer

STATUS_TOPIC, EXPERTISE_TOPIC, SCORES_TOPIC = "/scorer/status", "/scorer/expertise", "/scorer/scores"
QUERY_SRV, VERDICT_SRV, SCORES_SRV = "/scorer/alignment_query", "/scorer/alignment_verdict", "/scorer/get_scores"
CLOSED_IDS_KEPT = 256  # answered/expired query ids remembered, to tell a client why an id is refused
STOP_JOIN_S = 10.0  # longest a stop waits for the epoch in progress


class _Stopped(Exception):
    """Raised from the progress callback to end a fit early when the node is stopped."""


@dataclass
class _OpenQuery:
    revision: int
    queries: list[AlignmentQuery]
    expires: float  # time.monotonic()


class ScorerNode(Node):
    def __init__(self) -> None:
        super().__init__("scorer")
        d = Stage1Config()
        self.output_dir = Path(
            declare(self, "output_dir", "scorer_output", "folder for the model, scores and the restart cache (resume)")
        )
        self.expected = declare(
            self,
            "expected_demonstrators",
            0,
            "start once this many demonstrators are complete (0: when chunks stop coming)",
        )
        self.settle_s = declare(self, "settle_s", 3.0, "with expected_demonstrators 0: quiet time before starting, s")
        self.wait_for_verdict = declare(
            self, "wait_for_verdict", True, "hold the expertise until an expert verdict arrives (or the timeout)"
        )
        self.verdict_timeout_s = declare(self, "verdict_timeout_s", 120.0, "how long to wait for a verdict, s")
        self.score_chunk = declare(self, "score_chunk_size", 10_000, "scores per published ScoreChunk")
        self.min_samples = declare(
            self, "min_samples", 20, "skip (with a warning) a demonstrator with fewer usable samples than this"
        )
        self.query_ttl_s = declare(self, "query_ttl_s", 600.0, "an unanswered alignment query expires after this, s")
        self.max_open_queries = declare(
            self, "max_open_queries", 8, "unanswered queries kept at once; a new one drops the oldest"
        )
        threads = declare(self, "torch_threads", 1, "torch threads for training (2 cores here: 1)")
        self.viewer_settings = {k: declare(self, k, default, text) for k, (default, text) in VIEWER_SETTINGS.items()}
        self.viewer: RerunViewer | None = None  # the live view (viewer.py), opened when training starts
        self.config = Stage1Config(
            model=declare(self, "model", d.model, "auto (paper or consensus, by held-out fit) | paper | consensus"),
            e_step=declare(self, "e_step", d.e_step, "E-step: hard (paper) | soft | posterior | hybrid"),
            pool=declare(self, "pool", d.pool, "sample (paper) | episode: pool f's log-odds over each episode"),
            pool_steps=declare(self, "pool_steps", d.pool_steps, "pool = episode: how many final E-steps pool"),
            restarts=declare(self, "restarts", d.restarts, "random EM restarts R"),
            epochs=declare(self, "epochs", d.epochs, "M-step epochs per restart"),
            lr=declare(self, "lr", d.lr, "Adam learning rate of f"),
            batch_size=declare(self, "batch_size", d.batch_size, "minibatch size"),
            n_queries=declare(self, "n_queries", d.n_queries, "alignment queries offered to the expert"),
            seed=declare(self, "seed", d.seed, "random seed"),
            device=declare(self, "device", d.device, "torch device: cpu, or cuda where present"),
            holdout=declare(self, "holdout", d.holdout, "fraction held out for the identifiability test"),
            min_heldout_t=declare(self, "min_heldout_t", d.min_heldout_t, "held-out t a restart must exceed"),
            dispersion_eps=declare(self, "dispersion_eps", d.dispersion_eps, "Var(alpha) a restart must exceed"),
        )
        torch.set_num_threads(threads)
        self._folder = FolderLock(self.output_dir, "scorer node").acquire()  # one writer per output folder
        # The first optimiser pulls in torch._dynamo and sympy (~1 s of imports holding the GIL):
        # do it now, not in the training thread, where it stalled service calls by up to 180 ms.
        torch.optim.Adam([torch.zeros(1, requires_grad=True)])
        self.fleet = FleetInput(self)
        self.phase, self.message = "waiting", ""
        self.progress: Stage1Progress | None = None
        self.result: Stage1Result | None = None
        self.dataset: FleetDataset | None = None
        self.skipped: dict[str, str] = {}  # demonstrator id -> why it was not scored
        self.revision = 0
        self.run_id = ""
        self._queries: OrderedDict[str, _OpenQuery] = OrderedDict()
        self._closed: OrderedDict[str, str] = OrderedDict()  # query id -> why it is no longer open
        self._verdict: str | None = None  # the verdict this fit has had, as told to the user
        self._deadline = math.inf
        self._lock = threading.Lock()
        self._worker: threading.Thread | None = None
        self._stop = threading.Event()
        self._failed_at = math.inf
        self.exit_code: int | None = None  # set when the node must exit (nodes/common.run)

        self._status = self.create_publisher(ScorerStatus, STATUS_TOPIC, STATUS)
        self._expertise = self.create_publisher(FleetExpertise, EXPERTISE_TOPIC, LATCHED)
        self._scores = self.create_publisher(ScoreChunk, SCORES_TOPIC, REPLAYED_STREAM)
        self.create_service(GetAlignmentQuery, QUERY_SRV, self._on_query)
        self.create_service(SubmitAlignmentVerdict, VERDICT_SRV, self._on_verdict)
        self.create_service(GetScores, SCORES_SRV, self._on_get_scores)
        self.create_timer(0.5, self._tick)

    # -- input -----------------------------------------------------------------------------------
    def _ready(self) -> bool:
        complete, incomplete = self.fleet.assembler.complete(), self.fleet.assembler.incomplete()
        if len(complete) < 2 or incomplete:
            return False
        if self.expected > 0:
            return len(complete) >= self.expected
        return time.monotonic() - self.fleet.last_chunk >= self.settle_s

    # -- training --------------------------------------------------------------------------------
    def _tick(self) -> None:
        if self.phase == "waiting" and self._ready():
            self.fleet.started = True
            self.run_id = f"{self.fleet.assembler.checksum():08x}-s{self.config.seed}"
            try:
                self.dataset = self._usable_fleet()
                self.viewer = open_viewer(
                    self.viewer_settings, self.output_dir, FleetView.of(self.dataset), self.run_id
                )
            except (FleetError, ViewerError) as err:
                self._fail(str(err))
                return
            self.phase, self.message = (
                "training",
                f"{len(self.dataset)} demonstrators, {self.dataset.num_samples} samples",
            )
            self.get_logger().info(f"Stage 1 starts: {self.message}")
            self._worker = threading.Thread(target=self._train, name="stage1", daemon=True)
            self._worker.start()
        if self.phase == "awaiting_verdict" and time.monotonic() > self._deadline:
            with self._lock:
                self.result.apply_alignment(AlignmentOutcome("timeout"))
                self._publish_results()
            self.phase, self.message = "done", "no verdict before the timeout: orientation unverified"
            self.get_logger().warning(self.message)
        if self.phase == "failed" and time.monotonic() - self._failed_at > FAILED_EXIT_S:
            self.exit_code = 1
        self._publish_status()

    def _usable_fleet(self) -> FleetDataset:
        """The complete demonstrators that can be scored (core/screening.py); the others are skipped with a
        warning and recorded in model.json. FleetError if fewer than 2 remain."""
        asm = self.fleet.assembler
        usable, self.skipped = screen_demonstrators({d: asm.arrays(d) for d in asm.complete()}, self.min_samples)
        for demo_id, why in self.skipped.items():
            self.get_logger().warning(f"demonstrator skipped: {demo_id!r}: {why}")
        return asm.dataset(usable)

    def _train(self) -> None:
        try:
            result = fit_stage1(
                self.dataset, self.config, progress=self._on_progress, cache_dir=self.output_dir / "restarts"
            )
        except _Stopped:
            self.get_logger().info("stopped before Stage 1 finished: a restart resumes from the finished restarts")
            return
        except Exception as err:  # the thread's boundary: every failure is reported, none lost with the thread
            self.get_logger().error(f"Stage 1 failed:\n{traceback.format_exc()}")
            known = isinstance(err, (NotIdentifiableError, FleetError, ValueError))  # their messages say it all
            self._fail(str(err) if known else f"{type(err).__name__}: {err}")
            return
        with self._lock:
            self.result = result
            if self.wait_for_verdict and self.config.n_queries > 0:
                self._deadline = time.monotonic() + self.verdict_timeout_s
                self.phase = "awaiting_verdict"
                self.message = f"call {QUERY_SRV} and answer on {VERDICT_SRV} within {self.verdict_timeout_s:g} s"
                self._save(self._run_record())
            else:
                self._publish_results()
                self.phase, self.message = "done", "orientation not verified by an expert"
        self.get_logger().info(f"Stage 1 finished in {result.timing['total_s']:.1f} s: {self.message}")
        advice = result.pooling_advice()
        if advice:
            self.get_logger().warning(advice)

    def _fail(self, reason: str) -> None:
        """Phase `failed` with the reason, logged and published now; the node exits FAILED_EXIT_S later."""
        self.phase, self.message = "failed", reason
        self._failed_at = time.monotonic()
        self.get_logger().error(f"Stage 1 failed: {reason}")
        self._publish_status()

    def _on_progress(self, p: Stage1Progress) -> None:
        """Called after every epoch: where a stop request ends the fit."""
        self.progress = p
        if self.viewer is not None:
            self.viewer.on_progress(p)
        if self._stop.is_set():
            raise _Stopped

    def close(self) -> None:
        """Stop the fit at its next epoch and wait for the thread, so that rclpy and the interpreter are
        never shut down under a running torch thread (that aborted with SIGABRT)."""
        self._stop.set()
        if self._worker is not None:
            self._worker.join(timeout=STOP_JOIN_S)
        if self.viewer is not None:
            self.viewer.close(self.message if self.phase == "failed" else "")
            if self.viewer.stream_error:
                self.get_logger().warning(self.viewer.stream_error)
        if not self.training():
            self._folder.release()

    def training(self) -> bool:
        return self._worker is not None and self._worker.is_alive()

    def _run_record(self) -> dict:
        """What model.json records about this run besides the fit: its id and the demonstrators skipped."""
        return {"run_id": self.run_id, "skipped_demonstrators": self.skipped}

    def _save(self, extra: dict) -> tuple[Path, Trust]:
        """Write the run with its trust verdict, assessed on the result as it stands (after any flip)."""
        trust = assess(self.result, self.dataset)
        return save_run(self.result, self.output_dir, extra, dataset=self.dataset, trust=trust), trust

    def _publish_results(self) -> None:
        """Save and publish expertise and scores (caller holds the lock)."""
        res = self.result
        self.revision += 1
        model_dir, trust = self._save({**self._run_record(), "revision": self.revision})
        if not trust.trusted:
            self.get_logger().warning(verdict_line(trust.trusted, trust.reasons))
        if self.viewer is not None:
            self.viewer.on_result(res, trust)
        msg = FleetExpertise(
            run_id=f"{self.run_id}-r{self.revision}",
            e_step=self.config.e_step,
            pool=self.config.pool if res.pooled else "sample",
            homogeneity=float("nan") if res.homogeneity is None else res.homogeneity,
            restarts_total=len(res.restarts),
            restarts_accepted=sum(r.accepted for r in res.restarts),
            selected_restart=res.selected,
            dispersion=float(np.var(res.alpha)),
            alignment=res.alignment.status,
            model_dir=str(model_dir.resolve()),
            model=res.config.model,  # the model fitted (a choosing setting resolves to one)
            trusted=trust.trusted,
            trust_reasons=list(trust.reasons),
            interval_level=LEVEL,
            demonstrators=[
                DemonstratorExpertise(
                    demonstrator_id=i,
                    alpha=float(a),
                    num_samples=len(s),
                    num_dropped=res.dropped.get(i, 0),
                    alpha_low=float(lo),
                    alpha_high=float(hi),
                )
                for i, a, s, lo, hi in zip(res.ids, res.alpha, res.scores, trust.low, trust.high, strict=True)
            ],
        )
        msg.header.stamp = self.get_clock().now().to_msg()
        self._expertise.publish(msg)
        for demo_id, scores in zip(res.ids, res.scores, strict=True):
            for start in range(0, len(scores), self.score_chunk):
                part = scores[start : start + self.score_chunk]
                chunk = ScoreChunk(
                    run_id=msg.run_id,
                    demonstrator_id=demo_id,
                    first_index=start,
                    scores=f32(part),
                    last=start + len(part) >= len(scores),
                )
                chunk.header.stamp = msg.header.stamp
                self._scores.publish(chunk)

    def _publish_status(self) -> None:
        p = self.progress
        msg = ScorerStatus(
            phase=self.phase,
            message=self.message,
            restarts_total=self.config.restarts,
            epochs_total=self.config.epochs,
            eta_s=math.nan,
        )
        if p is not None:
            msg.restart, msg.epoch, msg.dispersion = p.restart, p.epoch, p.dispersion
            msg.eta_s = p.eta_s if self.phase == "training" else 0.0
        if self.phase == "waiting":
            msg.message = (
                f"{len(self.fleet.assembler.complete())} demonstrators complete; still incomplete: "
                f"{self.fleet.assembler.incomplete() or 'none'}"
            )
        msg.header.stamp = self.get_clock().now().to_msg()
        self._status.publish(msg)

    # -- services --------------------------------------------------------------------------------
    def _on_query(self, request: GetAlignmentQuery.Request, response: GetAlignmentQuery.Response):
        with self._lock:
            if self.result is None:
                response.ok, response.message = False, f"no model yet (phase {self.phase}): try again later"
                return response
            n = request.n or self.config.n_queries
            if not 1 <= n <= MAX_QUERY_SAMPLES:
                response.ok = False
                response.message = f"n = {n}: a query asks for 1 to {MAX_QUERY_SAMPLES} samples"
                return response
            self._expire_queries()
            queries = self.result.alignment_queries(self.dataset, n)
            query_id = uuid.uuid4().hex[:12]
            self._queries[query_id] = _OpenQuery(self.revision, queries, time.monotonic() + self.query_ttl_s)
            while len(self._queries) > self.max_open_queries:
                old, _ = self._queries.popitem(last=False)
                self._close(old, f"dropped unanswered when more than {self.max_open_queries} queries were open")
        response.ok, response.query_id = True, query_id
        response.message = (
            f"{len(queries)} samples: for each, is the predicted label right? (expires in {self.query_ttl_s:g} s)"
        )
        response.samples = [
            AlignmentSample(
                demonstrator_id=q.demonstrator_id,
                index=q.index,
                state=f32(q.state),
                action=f32(q.action),
                score=q.score,
                predicted_optimal=q.predicted_optimal,
            )
            for q in queries
        ]
        return response

    def _expire_queries(self) -> None:
        now = time.monotonic()
        for query_id in [q for q, entry in self._queries.items() if entry.expires < now]:
            del self._queries[query_id]
            self._close(query_id, f"expired unanswered after {self.query_ttl_s:g} s (query_ttl_s)")

    def _close(self, query_id: str, why: str) -> None:
        self._closed[query_id] = why
        while len(self._closed) > CLOSED_IDS_KEPT:
            self._closed.popitem(last=False)

    def _on_verdict(self, request: SubmitAlignmentVerdict.Request, response: SubmitAlignmentVerdict.Response):
        response.accepted = False
        with self._lock:
            self._expire_queries()
            entry = self._queries.get(request.query_id)
            if entry is None:
                why = self._closed.get(request.query_id)
                response.message = (
                    f"query_id {request.query_id!r} {why}; call {QUERY_SRV} for a new one"
                    if why
                    else f"unknown query_id {request.query_id!r}: call {QUERY_SRV} first and quote its id"
                )
                return response
            if entry.revision != self.revision:
                response.message = "this query predates the last flip: its predicted labels are stale; ask again"
                return response
            answers = list(request.label_correct)
            if len(answers) != len(entry.queries):
                response.message = f"{len(answers)} answers for {len(entry.queries)} samples: answer every sample once"
                return response
            if self._verdict is not None and not request.override:
                response.message = (
                    f"this model already has its verdict ({self._verdict}); to replace it, submit again with "
                    "override: true"
                )
                return response
            outcome = decide(entry.queries, answers)
            replaced = self._verdict
            self.result.apply_alignment(outcome)
            del self._queries[request.query_id]
            self._close(request.query_id, "is already answered")
            self._publish_results()
            self._verdict = f"{outcome.status}, {sum(answers)}/{len(answers)} labels right"
        self.phase = "done"
        self.message = f"expert verdict: {outcome.status} ({sum(answers)}/{len(answers)} labels right)"
        if replaced is not None:
            self.get_logger().warning(f"verdict override: {self.message} replaces the earlier verdict ({replaced})")
        else:
            self.get_logger().info(self.message)
        if outcome.advice:
            self.get_logger().warning(outcome.advice)
        response.accepted, response.flipped, response.message = True, outcome.flipped, self.message
        return response

    def _on_get_scores(self, request: GetScores.Request, response: GetScores.Response):
        with self._lock:
            if self.result is None:
                response.ok, response.message = False, f"no scores yet (phase {self.phase})"
                return response
            if request.demonstrator_id not in self.result.ids:
                response.ok = False
                response.message = f"unknown demonstrator {request.demonstrator_id!r}; known: {self.result.ids}"
                return response
            scores = self.result.scores[self.result.ids.index(request.demonstrator_id)]
        stop = len(scores) if request.stop == 0 else min(request.stop, len(scores))
        if request.stop and request.start > request.stop:
            response.ok = False
            response.message = f"start {request.start} > stop {request.stop}: give start <= stop (stop 0: to the end)"
            return response
        if request.start > stop:
            response.ok, response.message = False, f"start {request.start} is past the end ({len(scores)} samples)"
            return response
        response.ok, response.scores = True, f32(scores[request.start : stop])
        response.message = f"scores {request.start}..{stop} of {len(scores)}"
        return response


def main(args: list[str] | None = None) -> int:
    nodes: list[ScorerNode] = []

    def make() -> ScorerNode:
        nodes.append(ScorerNode())
        return nodes[-1]

    code = run(make, args)
    if nodes and nodes[0].training():  # an epoch longer than STOP_JOIN_S: leave before finalisation aborts
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    return code


if __name__ == "__main__":
    raise SystemExit(main())
