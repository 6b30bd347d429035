"""Episodes of a recording that does not say where they begin, found from its state times.

Rule `gap` (the default): a robot publishes its state at a steady rate while an episode runs, and
stops or pauses between episodes (reset, operator change), so a new episode begins wherever two
consecutive state messages are further apart than `factor` times the median period (5 by default:
jitter of a few periods stays one episode), or than a fixed `gap_s` when given. Rule `topic`: each
message on a marker topic begins an episode. Rule `bag`: one episode per bag.
"""

from __future__ import annotations

import numpy as np


def gap_episodes(stamps_ns: np.ndarray, factor: float, gap_s: float = 0.0) -> np.ndarray:
    """Episode number (0, 1, ...) of each of the sorted `stamps_ns`."""
    if len(stamps_ns) < 2:
        return np.zeros(len(stamps_ns), np.uint32)
    gaps = np.diff(stamps_ns)
    if gap_s > 0:
        threshold = gap_s * 1e9
    else:
        positive = gaps[gaps > 0]
        threshold = factor * float(np.median(positive)) if len(positive) else np.inf
    return np.concatenate([[0], np.cumsum(gaps > threshold)]).astype(np.uint32)


def marker_episodes(stamps_ns: np.ndarray, marker_ns: np.ndarray) -> np.ndarray:
    """Episode of each sorted stamp: how many markers came at or before it, numbered from 0 without holes."""
    before = np.searchsorted(np.sort(marker_ns), stamps_ns, side="right")
    return np.unique(before, return_inverse=True)[1].astype(np.uint32)


def steps_within(episodes: np.ndarray) -> np.ndarray:
    """Each sample's index inside its episode (episodes given in time order, non-decreasing)."""
    if not len(episodes):
        return np.zeros(0, np.uint32)
    starts = np.flatnonzero(np.concatenate([[True], episodes[1:] != episodes[:-1]]))
    index = np.arange(len(episodes))
    return (index - np.repeat(starts, np.diff(np.append(starts, len(episodes))))).astype(np.uint32)
