"""Supervised processes that never outlive their supervisor (the pipeline's nodes).

Kept free of ROS and torch: the pipeline imports it while only building its command line.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import signal


def die_with_parent() -> None:
    """When started by a supervisor that named itself in PARENT_ENV (the pipeline), get SIGTERM the
    moment it dies, kill -9 included (Linux's PR_SET_PDEATHSIG), and stop as on any SIGTERM. Asked
    here, in the node, not in a preexec_fn: code between fork and exec in a process with threads can
    deadlock. A supervisor that died before this call is caught by the parent pid having changed."""
    parent = os.environ.get(PARENT_ENV)
    if not parent:
        return
    try:
        prctl = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True).prctl
    except (OSError, AttributeError):  # not Linux: no orphan protection
        return
    prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    if os.getppid() != int(parent):
        os.kill(os.getpid(), signal.SIGTERM)


PARENT_ENV = "HETERO_IL_PARENT_PID"  # set by the pipeline for its nodes: the pid they must not outlive
PR_SET_PDEATHSIG = 1  # linux/prctl.h
