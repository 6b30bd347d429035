"""Independent jobs in worker processes, their progress relayed to the caller as it happens.

Stage 1's EM restarts share nothing but the (read-only) fleet, so on a machine with several cores
they run side by side. Processes, not threads: one torch thread per worker keeps each restart
bit-identical to a sequential run (same seeds, same kernels).
"""

from __future__ import annotations

import multiprocessing as mp
import os
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from queue import Empty
from typing import Any

_EVENTS: Any = None  # the worker's end of the progress queue, set by _init


def default_workers(jobs: int) -> int:
    """One worker per core this process may use, never more than there are jobs."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, min(jobs, cores))


def run_jobs(fn: Callable[..., Any], jobs: Sequence[tuple], workers: int, on_event: Callable[[Any], None]) -> list[Any]:
    """`fn(*job, report)` for every job, in order of `jobs`; `report(event)` reaches `on_event` in this process.

    With `workers` <= 1 (or one job) everything runs here, in order. A worker's exception is
    raised here; so is one raised by `on_event` (a caller's stop request). Either way the other
    workers are killed at once, not waited for: a stop must not wait for a whole restart.
    """
    if workers <= 1 or len(jobs) <= 1:
        return [fn(*job, on_event) for job in jobs]
    # fork, as torch's DataLoader workers: spawn would re-run the caller's main module in every
    # worker (a script without a __main__ guard would fit again, recursively). The child only
    # computes: it never touches the threads (DDS, the caller's) that it did not inherit.
    ctx = mp.get_context("fork")
    events = ctx.Queue()
    # the pool's workers are the children that appear after this: the executor forks them all in
    # the first submit, on this thread, so a stop finds every one, whether or not it has begun work
    before = {p.pid for p in mp.active_children()}
    pool = ProcessPoolExecutor(min(workers, len(jobs)), mp_context=ctx, initializer=_init, initargs=(events,))
    try:
        futures = [pool.submit(_call, fn, job) for job in jobs]
        pending = set(futures)
        while pending:
            _, pending = wait(pending, timeout=0.1, return_when=FIRST_COMPLETED)
            _drain(events, on_event)
            if any(f.exception() for f in futures if f.done()):
                break
        _drain(events, on_event)
        results = [f.result() for f in futures]
    except BaseException:
        _kill(pool, before)
        raise
    pool.shutdown(wait=True)
    return results


def _kill(pool: ProcessPoolExecutor, before: set[int]) -> None:
    """Stop every worker now: the executor itself would wait for their running jobs to end."""
    pool.shutdown(wait=False, cancel_futures=True)
    workers = [p for p in mp.active_children() if p.pid not in before]
    for p in workers:
        p.kill()
    for p in workers:
        p.join(timeout=5)
    pool.shutdown(wait=True)


def _drain(events, on_event: Callable[[Any], None]) -> None:
    while True:
        try:
            event = events.get_nowait()
        except Empty:
            return
        on_event(event)


def _init(events) -> None:
    global _EVENTS
    _EVENTS = events
    import torch

    torch.set_num_threads(1)


def _call(fn: Callable[..., Any], job: tuple) -> Any:
    return fn(*job, _EVENTS.put)
