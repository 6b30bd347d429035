"""A recorded fleet read and cut into chunks: what the ingest node publishes and the scorer, given a
fleet itself, takes in-process — one code path for both.

Per demonstrator its bags are read (bag_io/fleet.py), samples with NaN/inf rejected, the rest cut
into CRC-stamped chunks (fleet_transport.py) and a report says what was accepted and why anything
was not. A damaged or wrong bag is reported and skipped; the other demonstrators still flow. Bags
are only ever opened for reading.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from hetero_il_ros.app.contracts import Log
from hetero_il_ros.bag_io.fleet import find_fleet, read_demonstrator
from hetero_il_ros.fleet_transport import Chunk, make_chunks


@dataclass
class DemonstratorReport:
    """IngestReport's fields: status ok | partial | failed."""

    demonstrator_id: str
    bag_path: str
    status: str = "ok"
    accepted: int = 0
    rejected: int = 0
    reasons: list[str] = field(default_factory=list)


def ingest_fleet(
    location: str,
    given: dict,
    only: Sequence[str],
    source_id: str,
    chunk_size: int,
    log: Log,
    emit: Callable[[Chunk], None],
    reported: Callable[[DemonstratorReport], None] | None = None,
    stop: threading.Event | None = None,
) -> list[DemonstratorReport] | None:
    """Every demonstrator (or those in `only`) as chunks to `emit`, each one's report to `reported`;
    all reports, or None when the fleet itself cannot be found (logged)."""
    t0, total, reports = time.monotonic(), 0, []
    try:
        fleet = find_fleet(location, given)
    except (FileNotFoundError, ValueError) as err:
        log.error(f"cannot ingest: {err}")
        return None
    bags = fleet.bags
    for i, (demo_id, bag) in enumerate(bags.items()):
        if stop is not None and stop.is_set():
            return reports
        if only and demo_id not in only:
            continue
        report = DemonstratorReport(demo_id, ", ".join(map(str, bag)))
        rec, skipped = read_demonstrator(fleet, demo_id)
        for s in skipped:
            log.error(s.line())
        if rec is None:
            report.status = "failed"
            report.reasons = [s.reason if len(bag) == 1 else f"{s.bag}: {s.reason}" for s in skipped]
        else:
            finite = np.isfinite(rec.states).all(axis=1) & np.isfinite(rec.actions).all(axis=1)
            report.reasons = [f"bag {s.bag} skipped: {s.reason}" for s in skipped] + list(rec.problems)
            if not finite.all():
                bad = np.flatnonzero(~finite)
                report.reasons.append(
                    f"{len(bad)} samples with NaN/inf rejected (first at sample {bad[0]}, "
                    f"episode {rec.episodes[bad[0]]} step {rec.steps[bad[0]]})"
                )
            keep = np.flatnonzero(finite)
            report.accepted, report.rejected = len(keep), int(rec.rejected + (~finite).sum())
            report.status = "failed" if not len(keep) else ("partial" if report.rejected or report.reasons else "ok")
            if len(keep):
                for chunk in make_chunks(source_id, demo_id, str(rec.path), rec.take(keep), chunk_size):
                    emit(chunk)
                total += len(keep)
            for reason in report.reasons:
                log.warning(f"{demo_id} ({rec.path}): {reason}")
            log.info(f"[{i + 1}/{len(bags)}] {demo_id}: {report.accepted} samples sent, {report.rejected} rejected")
        reports.append(report)
        if reported is not None:
            reported(report)
    dt = time.monotonic() - t0
    log.info(
        f"ingest finished: {total} samples from {len(reports)} bags in {dt:.2f} s "
        f"({total / max(dt, 1e-9):.0f} samples/s)"
    )
    return reports
