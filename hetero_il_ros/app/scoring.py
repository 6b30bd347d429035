"""A Stage 1 scoring session without ROS: collect the fleet, fit, await the expert's verdict, publish.

The scorer node feeds it the reassembled fleet and drives `tick` from a timer; its services call
`query`, `verdict` and `scores`; it publishes what `publish` is handed. A test drives it directly.

- collect: it starts once `expected_demonstrators` are complete (or, with 0, after `settle_s`
  without a new chunk), with the demonstrators that can be scored (core/screening.py); the others
  are skipped with a warning and recorded in model.json; fewer than 2 left is a failure.
- fit: Stage 1 runs in a thread of its own, so the services answer while EM trains; finished EM
  restarts are kept in `output_dir/restarts`, so a restarted session with the same inputs resumes.
  Any exception there sets phase `failed` with the reason, and logs it.
- await verdict: one verdict per fit; a later one must set `override` (logged as a warning). A
  query asks for at most MAX_QUERY_SAMPLES samples, expires after `query_ttl_s`, and at most
  `max_open_queries` are kept (the oldest is dropped first); an answered, expired or dropped id is
  told so. No verdict within `verdict_timeout_s`: published with alignment `timeout`. Applying a
  verdict (it can train f anew) runs outside the session's lock on a copy of the result: the other
  services answer from the published result meanwhile, and a second verdict is refused until it is done.
- publish: results go to `output_dir` (model/, scores.npz, expertise.json, trust.json), with the
  alignment queries asked and the answers given, so a report shows them as they were.
- live view: with `viewer` set (viewer.py), the fit's progress and every published result also go
  to a Rerun recording, finished when the session closes.
"""

from __future__ import annotations

import copy
import math
import threading
import time
import traceback
import uuid
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from hetero_il_ros.app.contracts import ALIGNMENT_QUERY, ALIGNMENT_VERDICT, SCORER_EXPERTISE, Log, ScorerPhase
from hetero_il_ros.app.output_folder import take_output_folder
from hetero_il_ros.app.settings import ScorerSettings, ViewerSettings
from hetero_il_ros.core.alignment import MAX_QUERY_SAMPLES, AlignmentOutcome, AlignmentQuery, AlignmentStatus, decide
from hetero_il_ros.core.dataset import FleetDataset
from hetero_il_ros.core.em import Stage1Config, Stage1Progress, Stage1Result, fit_stage1
from hetero_il_ros.core.errors import FleetError, NotIdentifiableError
from hetero_il_ros.core.screening import screen_demonstrators
from hetero_il_ros.core.trust import Trust, assess
from hetero_il_ros.fleet_transport import FleetAssembler
from hetero_il_ros.run_output import save_run
from hetero_il_ros.tables import verdict_line
from hetero_il_ros.viewer import FleetView as LiveFleet
from hetero_il_ros.viewer import RerunViewer, ViewerError, open_viewer

CLOSED_IDS_KEPT = 256  # answered/expired query ids remembered, to tell a client why an id is refused
STOP_JOIN_S = 10.0  # longest a stop waits for the epoch in progress
ANSWERED_BY = "the expert"  # who answers the verdict service, as model.json records it


class _Stopped(Exception):
    """Raised from the progress callback to end a fit early when the session is stopped."""


@dataclass
class _OpenQuery:
    revision: int
    queries: list[AlignmentQuery]
    expires: float  # time.monotonic()


@dataclass(frozen=True)
class Results:
    """What is published after a fit or a verdict: the result as it stands and where it was saved."""

    run_id: str  # with the revision: <fleet checksum>-s<seed>-r<revision>
    result: Stage1Result
    trust: Trust
    model_dir: Path


@dataclass(frozen=True)
class Answer:
    """A service's answer: whether it did what was asked, what to tell the caller, and what it gives."""

    ok: bool
    message: str
    query_id: str = ""
    queries: Sequence[AlignmentQuery] = ()
    flipped: bool = False
    scores: np.ndarray | None = None


class FleetView(Protocol):
    """The fleet as the session sees it (nodes/fleet_input.py)."""

    assembler: FleetAssembler
    last_chunk: float  # time.monotonic() of the last chunk taken
    finished: bool | None  # a fleet read in-process: whether the read is over; None: a stream, never over
    error: str  # why the fleet cannot be read ('' while it can)


class ScoringSession:
    def __init__(
        self,
        settings: ScorerSettings,
        config: Stage1Config,
        log: Log,
        publish: Callable[[Results], None],
        viewer: ViewerSettings = ViewerSettings(),
        fleet_options: dict[str, Any] | None = None,
    ) -> None:
        """OutputFolderError, before anything is read or made, when `output_dir` cannot be this session's:
        inside `settings.fleet` (read with `fleet_options`), a file, or held by another writer."""
        self.settings, self.config, self.log, self.publish = settings, config, log, publish
        self.viewer_settings = viewer
        self.viewer: RerunViewer | None = None  # the live view, opened when the fit starts
        self.output_dir = Path(settings.output_dir)
        self._folder = take_output_folder(self.output_dir, "scorer node", "output_dir", settings.fleet, fleet_options)
        self.phase, self.message = ScorerPhase.WAITING, ""
        self.progress: Stage1Progress | None = None
        self.result: Stage1Result | None = None
        self.dataset: FleetDataset | None = None
        self.skipped: dict[str, str] = {}  # demonstrator id -> why it was not scored
        self.revision, self.run_id = 0, ""
        self.failed_at = math.inf
        self._queries: OrderedDict[str, _OpenQuery] = OrderedDict()
        self._closed: OrderedDict[str, str] = OrderedDict()  # query id -> why it is no longer open
        self._verdict: str | None = None  # the verdict this fit has had, as told to the user
        self._deadline = math.inf
        self._lock = threading.Lock()
        self._idle = threading.Event()  # cleared while a verdict is being applied
        self._idle.set()
        self._worker: threading.Thread | None = None
        self._stop = threading.Event()

    # -- collect and fit ---------------------------------------------------------------------------
    def tick(self, fleet: FleetView) -> None:
        """Start when the fleet is ready, publish on a verdict timeout (the node's timer calls this)."""
        if self.phase == ScorerPhase.WAITING:
            asm = fleet.assembler
            self.message = (
                f"{len(asm.complete())} demonstrators complete; still incomplete: {asm.incomplete() or 'none'}"
            )
            if fleet.error:
                self.fail(fleet.error)
            elif self._ready(fleet):
                self._start(asm)
        if self.phase == ScorerPhase.AWAITING_VERDICT and time.monotonic() > self._deadline:
            try:
                with self._lock:
                    self.result.apply_alignment(AlignmentOutcome(AlignmentStatus.TIMEOUT))
                    self._publish_results()
            except OSError as err:
                self._unsaved(err)
                return
            self.phase, self.message = ScorerPhase.DONE, "no verdict before the timeout: orientation unverified"
            self.log.warning(self.message)

    def _ready(self, fleet: FleetView) -> bool:
        """Read here: once the read is over. A stream: once the expected demonstrators are whole, or
        (expected 0) when chunks stopped coming for settle_s."""
        complete = fleet.assembler.complete()
        if fleet.finished is not None:
            return fleet.finished and bool(complete)
        if len(complete) < 2 or fleet.assembler.incomplete():
            return False
        if self.settings.expected_demonstrators > 0:
            return len(complete) >= self.settings.expected_demonstrators
        return time.monotonic() - fleet.last_chunk >= self.settings.settle_s

    def _start(self, fleet: FleetAssembler) -> None:
        try:
            records = {d: fleet.samples(d) for d in fleet.complete()}
            pairs = {d: (r.states, r.actions) for d, r in records.items()}
            usable, self.skipped = screen_demonstrators(pairs, self.settings.min_samples)
            for demo_id, why in self.skipped.items():
                self.log.warning(f"demonstrator skipped: {demo_id!r}: {why}")
            self.dataset = FleetDataset.from_samples({d: records[d] for d in usable})
            self.run_id = f"{fleet.checksum():08x}-s{self.config.seed}"
            self.viewer = open_viewer(self.viewer_settings, self.output_dir, LiveFleet.of(self.dataset), self.run_id)
        except (FleetError, ViewerError) as err:
            self.fail(str(err))
            return
        self.phase = ScorerPhase.TRAINING
        self.message = f"{len(self.dataset)} demonstrators, {self.dataset.num_samples} samples"
        self.log.info(f"Stage 1 starts: {self.message}")
        self._worker = threading.Thread(target=self._train, name="stage1", daemon=True)
        self._worker.start()

    def _train(self) -> None:
        try:
            result = fit_stage1(
                self.dataset,
                self.config,
                progress=self._on_progress,
                cache_dir=self.output_dir / "restarts",
                expert=self.settings.wait_for_verdict,
            )
        except _Stopped:
            self.log.info("stopped before Stage 1 finished: a restart resumes from the finished restarts")
            return
        except Exception as err:  # the thread's boundary: every failure is reported, none lost with the thread
            self.log.error(f"Stage 1 failed:\n{traceback.format_exc()}")
            known = isinstance(err, (NotIdentifiableError, FleetError, ValueError))  # their messages say it all
            self.fail(str(err) if known else f"{type(err).__name__}: {err}")
            return
        try:
            self._settle(result)
        except OSError as err:  # the fit is lost with the thread unless this says where it could not go
            self._unsaved(err)
            return
        self.log.info(f"Stage 1 finished in {result.timing['total_s']:.1f} s: {self.message}")
        if result.model_choice:
            self.log.info(f"model {result.config.model}: {result.model_choice['reason']}")
        if advice := result.pooling_advice():
            self.log.warning(advice)

    def _settle(self, result: Stage1Result) -> None:
        """Save the finished fit, then enter the phase that follows it: a phase that a watcher reads
        (status, `awaiting_verdict`) means that the run on disk is the one it names."""
        with self._lock:
            self.result = result
            if self.settings.wait_for_verdict and self.config.n_queries > 0:
                self._save(self._run_record())
                self._deadline = time.monotonic() + self.settings.verdict_timeout_s
                self.phase = ScorerPhase.AWAITING_VERDICT
                self.message = (
                    f"call {ALIGNMENT_QUERY.used} and answer on {ALIGNMENT_VERDICT.used} "
                    f"within {self.settings.verdict_timeout_s:g} s"
                )
            else:
                self._publish_results()
                self.phase, self.message = ScorerPhase.DONE, "orientation not verified by an expert"

    def _unsaved(self, err: OSError) -> None:
        """A result that could not be written: the session fails naming the folder, nothing published."""
        self.log.error(f"saving the result failed:\n{traceback.format_exc()}")
        self.fail(f"saving the result into {self.output_dir} failed ({err}): free space or fix it, then run again")

    def fail(self, reason: str) -> None:
        """Phase `failed` with the reason, logged; the node publishes it and exits."""
        self.phase, self.message = ScorerPhase.FAILED, reason
        self.failed_at = time.monotonic()
        self.log.error(f"Stage 1 failed: {reason}")

    def _on_progress(self, p: Stage1Progress) -> None:
        """Called after every epoch: where a stop request ends the fit."""
        self.progress = p
        if self.viewer is not None:
            self.viewer.on_progress(p)
        if self._stop.is_set():
            raise _Stopped

    def close(self) -> None:
        """Stop the fit at its next epoch and wait for the thread, and for a verdict being applied, so
        that the caller never shuts down under a running torch thread (that aborted with SIGABRT)."""
        self._stop.set()
        if self._worker is not None:
            self._worker.join(timeout=STOP_JOIN_S)
        self._idle.wait(timeout=STOP_JOIN_S)
        if self.viewer is not None:
            self.viewer.close(self.message if self.phase == ScorerPhase.FAILED else "")
            if self.viewer.stream_error:
                self.log.warning(self.viewer.stream_error)
        if not self.training():
            self._folder.release()

    def training(self) -> bool:
        """Whether f is being trained: by the fit, or by a verdict being applied."""
        return (self._worker is not None and self._worker.is_alive()) or not self._idle.is_set()

    # -- publish -----------------------------------------------------------------------------------
    def _run_record(self) -> dict:
        """What model.json records about this run besides the fit: its id, the demonstrators skipped,
        and who answered the alignment queries that the fit records."""
        return {"run_id": self.run_id, "skipped_demonstrators": self.skipped, "alignment_answered_by": ANSWERED_BY}

    def _save(self, extra: dict) -> tuple[Path, Trust]:
        """Write the run with its trust verdict, assessed on the result as it stands (after any flip)."""
        trust = assess(self.result, self.dataset)
        return save_run(self.result, self.output_dir, extra, dataset=self.dataset, trust=trust), trust

    def _publish_results(self) -> None:
        """Save and publish (caller holds the lock)."""
        self.revision += 1
        model_dir, trust = self._save({**self._run_record(), "revision": self.revision})
        if not trust.trusted or trust.cautions:
            self.log.warning(verdict_line(trust.trusted, trust.reasons, trust.cautions))
        if self.viewer is not None:
            self.viewer.on_result(self.result, trust)
        self.publish(Results(f"{self.run_id}-r{self.revision}", self.result, trust, model_dir))

    # -- services ----------------------------------------------------------------------------------
    def query(self, n: int) -> Answer:
        """An alignment query of `n` samples (0: n_queries), kept open under a new id."""
        with self._lock:
            if self.result is None:
                return Answer(False, f"no model yet (phase {self.phase}): try again later")
            n = n or self.config.n_queries
            if not 1 <= n <= MAX_QUERY_SAMPLES:
                return Answer(False, f"n = {n}: a query asks for 1 to {MAX_QUERY_SAMPLES} samples")
            self._expire_queries()
            queries = self.result.alignment_queries(self.dataset, n)
            query_id = uuid.uuid4().hex[:12]
            ttl, most = self.settings.query_ttl_s, self.settings.max_open_queries
            self._queries[query_id] = _OpenQuery(self.revision, queries, time.monotonic() + ttl)
            while len(self._queries) > most:
                old, _ = self._queries.popitem(last=False)
                self._close(old, f"dropped unanswered when more than {most} queries were open")
        message = f"{len(queries)} samples: for each, is the predicted label right? (expires in {ttl:g} s)"
        return Answer(True, message, query_id, queries)

    def _expire_queries(self) -> None:
        now = time.monotonic()
        for query_id in [q for q, entry in self._queries.items() if entry.expires < now]:
            del self._queries[query_id]
            self._close(query_id, f"expired unanswered after {self.settings.query_ttl_s:g} s (query_ttl_s)")

    def _close(self, query_id: str, why: str) -> None:
        self._closed[query_id] = why
        while len(self._closed) > CLOSED_IDS_KEPT:
            self._closed.popitem(last=False)

    def verdict(self, query_id: str, answers: Sequence[bool], override: bool) -> Answer:
        """The expert's answers to query `query_id`: flip or keep f, save, publish; a refusal changes nothing.

        Applying them can train f anew (a rival fit weighed per operator, core/rival.py: 4.5 s on 6 × 5000
        samples with bfloat16, longer on a larger fleet), so that runs on a copy of the result outside the
        session's lock: `query` and `scores` answer from the result as it stands, and a second verdict
        meanwhile is refused. If applying fails, the session is as it was and the query is closed.
        """
        answers = list(answers)
        with self._lock:
            entry, refusal = self._verdict_entry(query_id, answers, override)
            if refusal is not None:
                return refusal
            del self._queries[query_id]
            self._close(query_id, "is already answered")
            fitted, replaced, candidate = self.result.config.model, self._verdict, copy.deepcopy(self.result)
            was_deadline, was_message = self._deadline, self.message
            self._deadline, self.message = math.inf, "applying the expert's verdict"
            self._idle.clear()
        try:
            try:
                kept = candidate.aligned(decide(entry.queries, answers), self.dataset)
            except Exception as err:  # the caller's thread must not take the session's state down with it
                self.log.error(f"applying the verdict on query {query_id!r} failed:\n{traceback.format_exc()}")
                with self._lock:
                    self._deadline, self.message = was_deadline, was_message
                    self._close(query_id, "was answered, but applying that verdict failed")
                return Answer(
                    False,
                    f"applying the verdict failed ({type(err).__name__}: {err}); nothing changed: call "
                    f"{ALIGNMENT_QUERY.used} for a new query to answer",
                )
            outcome = kept.alignment  # as applied, to the fit kept
            message = f"expert verdict: {outcome.describe()}"
            contested = (kept.model_choice or {}).get("per_operator")
            if kept.config.model != fitted:
                message += f"; the {kept.config.model} fit is kept: {kept.model_choice['reason']}"
            elif contested:
                message += f"; {contested['reason']}"
            with self._lock:  # phase and message change together: `done` never shows "applying ..."
                self.result = kept
                try:
                    self._publish_results()
                except OSError as err:  # as at the fit's end: the session fails naming the folder
                    self._unsaved(err)
                    return Answer(False, f"the verdict was applied but could not be saved: {self.message}")
                self._verdict = outcome.describe()
                self.phase, self.message = ScorerPhase.DONE, message
        finally:
            self._idle.set()
        if replaced is not None:
            self.log.warning(f"verdict override: {self.message} replaces the earlier verdict, {replaced}")
        else:
            self.log.info(self.message)
        if outcome.advice:
            self.log.warning(outcome.advice)
        return Answer(True, self.message, flipped=outcome.flipped)

    def _verdict_entry(
        self, query_id: str, answers: Sequence[bool], override: bool
    ) -> tuple[_OpenQuery | None, Answer | None]:
        """The open query these answers are for, or the refusal that says why they cannot be taken
        (caller holds the lock)."""
        if not self._idle.is_set():
            return None, Answer(
                False,
                f"another verdict is being applied: its result comes on {SCORER_EXPERTISE.used}; to replace it, "
                "submit again after that with override: true",
            )
        self._expire_queries()
        entry = self._queries.get(query_id)
        if entry is None:
            why = self._closed.get(query_id)
            if why:
                return None, Answer(False, f"query_id {query_id!r} {why}; call {ALIGNMENT_QUERY.used} for a new one")
            return None, Answer(
                False, f"unknown query_id {query_id!r}: call {ALIGNMENT_QUERY.used} first and quote its id"
            )
        if entry.revision != self.revision:
            return None, Answer(
                False,
                f"query_id {query_id!r} was asked before the result now published ({self.run_id}-r{self.revision}, "
                f"after a verdict or a timeout): its predicted labels may be stale; call {ALIGNMENT_QUERY.used} "
                "for a new one",
            )
        if len(answers) != len(entry.queries):
            return None, Answer(
                False, f"{len(answers)} answers for {len(entry.queries)} samples: answer every sample once"
            )
        if self._verdict is not None and not override:
            return None, Answer(
                False,
                f"this model already has its verdict, {self._verdict}; to replace it, submit again with override: true",
            )
        return entry, None

    def scores(self, demonstrator_id: str, start: int, stop: int) -> Answer:
        """Scores start..stop (stop 0: to the end) of one demonstrator."""
        with self._lock:
            if self.result is None:
                return Answer(False, f"no scores yet (phase {self.phase})")
            if demonstrator_id not in self.result.ids:
                return Answer(False, f"unknown demonstrator {demonstrator_id!r}; known: {self.result.ids}")
            scores = self.result.scores[self.result.ids.index(demonstrator_id)]
        end = len(scores) if stop == 0 else min(stop, len(scores))
        if stop and start > stop:
            return Answer(False, f"start {start} > stop {stop}: give start <= stop (stop 0: to the end)")
        if start > end:
            return Answer(False, f"start {start} is past the end ({len(scores)} samples)")
        return Answer(True, f"scores {start}..{end} of {len(scores)}", scores=scores[start:end])
