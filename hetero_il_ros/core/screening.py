"""Which demonstrators of a fleet can be scored at all, and why the others cannot.

One unusable demonstrator (another robot's dims, every sample NaN, a handful of samples that would
get a confident α̂ from nothing) must not stop the fleet: it is skipped with its reason, and only
fewer than two usable ones are fatal (expertise is relative: it needs two operators to compare).
A demonstrator whose samples are exactly another's (a bag copied under a second name) is skipped
too: two copies of one recording look like two operators of one skill, which pulls the consensus
toward that recording's behaviour, and no two real recordings agree to the last bit.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from hetero_il_ros.core.errors import FleetError

MIN_DEMONSTRATORS = 2


def screen_demonstrators(
    arrays: Mapping[str, tuple[np.ndarray, np.ndarray]], min_samples: int
) -> tuple[list[str], dict[str, str]]:
    """(usable ids in the given order, {skipped id: reason}), as `screen`.
    FleetError when fewer than MIN_DEMONSTRATORS are usable, naming every skipped one and why."""
    usable, skipped = screen(arrays, min_samples)
    if len(usable) < MIN_DEMONSTRATORS:
        reasons = "; ".join(f"{k!r}: {why}" for k, why in skipped.items())
        raise FleetError(
            f"{len(usable)} scorable demonstrators ({usable}) after skipping {len(skipped)} ({reasons}): "
            f"Stage 1 needs {MIN_DEMONSTRATORS} or more"
        )
    return usable, skipped


def screen(arrays: Mapping[str, tuple[np.ndarray, np.ndarray]], min_samples: int) -> tuple[list[str], dict[str, str]]:
    """(usable ids in the given order, {skipped id: reason}); never raises. The fleet's dims are the
    most common ones; a usable demonstrator has them and at least `min_samples` finite samples."""
    dims = [(np.shape(s)[1], np.shape(a)[1]) for s, a in arrays.values() if np.ndim(s) == np.ndim(a) == 2]
    fleet_dims = max(set(dims), key=dims.count) if dims else None
    usable, skipped = [], {}
    seen: dict[tuple, list[str]] = {}  # a cheap key of each usable demonstrator's samples -> who has it
    for demo_id, (states, actions) in arrays.items():
        states, actions = np.asarray(states), np.asarray(actions)
        if states.ndim != 2 or actions.ndim != 2 or (states.shape[1], actions.shape[1]) != fleet_dims:
            shape = f"{states.shape[1]}/{actions.shape[1]}" if states.ndim == actions.ndim == 2 else "not 2-D"
            skipped[demo_id] = f"state/action dims {shape}, the fleet's {fleet_dims}"
            continue
        finite = int((np.isfinite(states).all(axis=1) & np.isfinite(actions).all(axis=1)).sum())
        if finite < min_samples:
            skipped[demo_id] = f"{finite} usable of {len(states)} samples, min_samples {min_samples}"
            continue
        key = (states.shape, states[:_KEY_ROWS].tobytes(), actions[:_KEY_ROWS].tobytes())
        twin = next((o for o in seen.get(key, []) if _same(arrays[o], (states, actions))), None)
        if twin is not None:
            skipped[demo_id] = (
                f"its {len(states)} samples are exactly those of {twin!r} (one recording under two names?): "
                f"scored once, as {twin!r}"
            )
            continue
        seen.setdefault(key, []).append(demo_id)
        usable.append(demo_id)
    return usable, skipped


_KEY_ROWS = 16  # rows a demonstrator's key reads: only demonstrators that agree on these are compared whole


def _same(a: tuple[np.ndarray, np.ndarray], b: tuple[np.ndarray, np.ndarray]) -> bool:
    return all(np.array_equal(np.asarray(x), y, equal_nan=True) for x, y in zip(a, b, strict=True))
