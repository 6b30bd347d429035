"""The suite's contracts: every topic and service name, phase, status and exit code, declared once.

Nodes, the CLI, the pipeline and the console import these; none of them imports another's module
for a name. No ROS here, so the offline tools (and the torch-free console) stay light.

Names follow ROS name resolution, so `-r __ns:=/robot1` and remapping work as ROS users expect:

- A node's own topics and services are private (`~/status`): they resolve under its fully
  qualified name, `/scorer/status` at the root namespace, `/robot1/scorer/status` in `/robot1`.
- Consumers name them relative to their own namespace (`scorer/status`): a trainer or oracle in
  `/robot1` finds the scorer in `/robot1`. A provider renamed with `-r __node:=X` moves its private
  names along; its consumers then remap (`-r scorer/expertise:=X/expertise`).
- The fleet stream belongs to no single node: any number of ingest nodes (one per shard, each with
  its own name) publish into it, so it is a relative `fleet/...` name on both sides
  (`/fleet/demonstrations` at the root, `/robot1/fleet/demonstrations` in `/robot1`).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum
from typing import Protocol

from hetero_il_ros.core.alignment import AlignmentStatus

__all__ = ["AlignmentStatus"]  # the core's list is the message's list (FleetExpertise.ALIGNMENT_*)


@dataclass(frozen=True)
class Name:
    """A topic or service: `owner` is the node that provides it, or `fleet` for the shared stream."""

    owner: str
    leaf: str
    private: bool = True

    @property
    def provided(self) -> str:
        """As the providing node creates it."""
        return f"~/{self.leaf}" if self.private else self.used

    @property
    def used(self) -> str:
        """As a consumer names it, relative to the consumer's namespace."""
        return f"{self.owner}/{self.leaf}"

    def at(self, namespace: str = "/") -> str:
        """The absolute name in `namespace` (for messages to users, and tests)."""
        return f"{namespace.rstrip('/')}/{self.used}"


SCORER_STATUS = Name("scorer", "status")  # ScorerStatus, best effort
SCORER_EXPERTISE = Name("scorer", "expertise")  # FleetExpertise, latched
SCORER_SCORES = Name("scorer", "scores")  # ScoreChunk, replayed to late subscribers
ALIGNMENT_QUERY = Name("scorer", "alignment_query")  # GetAlignmentQuery
ALIGNMENT_VERDICT = Name("scorer", "alignment_verdict")  # SubmitAlignmentVerdict
GET_SCORES = Name("scorer", "get_scores")  # GetScores
TRAINER_PROGRESS = Name("trainer", "progress")  # TrainerProgress, replayed to late subscribers
FLEET_DEMONSTRATIONS = Name("fleet", "demonstrations", private=False)  # DemonstrationChunk, from every ingest
INGEST_SUMMARY = Name("fleet", "ingest_summary", private=False)  # IngestSummary, latched, one per ingest


class Log(Protocol):
    """What the sessions log through: a node's rclpy logger, or a logging.Logger without ROS."""

    def info(self, message: str) -> object: ...
    def warning(self, message: str) -> object: ...
    def error(self, message: str) -> object: ...


class ScorerPhase(StrEnum):
    """ScorerStatus.phase (its PHASE_* constants)."""

    WAITING = "waiting"
    TRAINING = "training"
    AWAITING_VERDICT = "awaiting_verdict"
    DONE = "done"
    FAILED = "failed"


HOLDS_MODEL = (ScorerPhase.AWAITING_VERDICT, ScorerPhase.DONE, ScorerPhase.FAILED)  # the console may stop waiting


class TrainerPhase(StrEnum):
    """TrainerProgress.phase (its PHASE_* constants); WAITING is never published, only held by the node."""

    WAITING = "waiting"
    TRAINING = "training"
    DONE = "done"
    FAILED = "failed"


# TrainerProgress.message of the last iteration and of a failure start with these, for people reading it;
# programs read `phase`.
DONE_PREFIX = "done: "
FAILED_PREFIX = "failed: "

# Exit codes of every command and node process.
EXIT_OK = 0
EXIT_FAILED = 1  # the job ran and did not succeed: unscorable fleet, a node failed, a verdict refused
EXIT_USAGE = 2  # bad arguments or unreadable input
EXIT_UNTRUSTED = 3  # hetero-il score: the result was written but failed a trust check
EXIT_INTERRUPTED = 130  # stopped by the user before the end (nothing sent, nothing half-written)
