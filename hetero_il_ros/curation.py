"""Choosing the pseudo-optimal subset of a scored fleet, and writing it out for whoever trains next.

Two rules: `threshold` keeps every sample with score > t; `top_k` keeps the floor(k·N) samples
with the highest scores among all N of the fleet, whatever demonstrator they come from (the
point of scoring is that a poor operator's good steps are as good as anyone's). Ties are broken
by fleet order (demonstrator, then sample), so the same run always keeps the same samples.

The export is a folder: `curated.npz` (arrays for a trainer), `bags/` (the kept DemoSample
messages, one bag per demonstrator plus a fleet.yaml, so every bag tool here reads it as a fleet)
and `manifest.json` (the rule, what it kept, and where everything came from).
"""

from __future__ import annotations

import itertools
import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import yaml

from hetero_il_ros.core.atomic import atomic_savez, atomic_write_text
from hetero_il_ros.core.samples import Samples

RULES = ("threshold", "top_k")
WEIGHTS = ("score", "alpha")  # what each exported sample's weight is: its own score, or its operator's α̂
CURATED_NPZ = "curated.npz"
MANIFEST_JSON = "manifest.json"
BAGS_DIR = "bags"


@dataclass(frozen=True, kw_only=True)
class ScoredDemonstrator(Samples):
    """One demonstrator's scored samples (with episodes, steps and bag stamps: the exports write
    them back out on the bag's timeline) and where they came from."""

    demonstrator_id: str
    scores: np.ndarray  # (n,)
    source_index: np.ndarray  # (n,) row of each sample in the source recording
    alpha: float  # estimated expertise
    source_bag: Path | None = None


@dataclass(frozen=True)
class Selection:
    rule: str
    parameter: float
    keep: list[np.ndarray]  # per demonstrator, a bool mask over its scored samples

    @property
    def kept(self) -> int:
        return int(sum(k.sum() for k in self.keep))


def select(scores: Sequence[np.ndarray], rule: str, parameter: float) -> Selection:
    """Which samples to keep under `rule` (threshold: 0 <= t < 1; top_k: 0 < k <= 1); never none."""
    scores = [np.asarray(s, np.float32) for s in scores]
    if any(not np.isfinite(s).all() for s in scores):
        raise ValueError("scores contain NaN or inf: rescore the fleet")
    if rule == "threshold":
        if not 0.0 <= parameter < 1.0:
            raise ValueError(f"threshold must lie in [0, 1) (scores are probabilities), got {parameter}")
        keep = [s > parameter for s in scores]
    elif rule == "top_k":
        if not 0.0 < parameter <= 1.0:
            raise ValueError(f"top-k is a fraction of all samples in (0, 1], got {parameter}")
        flat = np.concatenate(scores)
        n_keep = top_k_count(parameter, len(flat))
        order = np.argsort(-flat, kind="stable")  # stable: equal scores keep fleet order
        mask = np.zeros(len(flat), bool)
        mask[order[:n_keep]] = True
        bounds = np.cumsum([0] + [len(s) for s in scores])
        keep = [mask[a:b] for a, b in itertools.pairwise(bounds)]
    else:
        raise ValueError(f"rule must be one of {RULES}, got {rule!r}")
    selection = Selection(rule, parameter, keep)
    if selection.kept == 0:
        highest = max(float(s.max()) for s in scores if len(s))
        raise ValueError(f"{rule} {parameter} keeps no sample of {sum(map(len, scores))} (highest score {highest:.4f})")
    return selection


def sample_weights(demo: ScoredDemonstrator, rule: str) -> np.ndarray:
    """Per sample, the weight for weighted cloning (loss_i · w_i): its score, or its operator's α̂."""
    if rule == "score":
        return np.asarray(demo.scores, np.float32)
    if rule == "alpha":
        return np.full(len(demo.scores), demo.alpha, np.float32)
    raise ValueError(f"weights must be one of {WEIGHTS}, got {rule!r}")


def kept_runs(demo: ScoredDemonstrator, keep: np.ndarray) -> list[np.ndarray]:
    """Rows of `demo` kept, split into runs of consecutive steps of one episode: the episodes of formats
    whose learners read consecutive frames (LeRobot, Minari), so that a cut is never bridged."""
    rows = np.flatnonzero(keep)
    rows = rows[np.lexsort((demo.steps[rows], demo.episodes[rows]))]
    if not len(rows):
        return []
    ep, st = demo.episodes[rows].astype(np.int64), demo.steps[rows].astype(np.int64)
    breaks = np.flatnonzero((ep[1:] != ep[:-1]) | (st[1:] != st[:-1] + 1)) + 1
    return np.split(rows, breaks)


def top_k_count(k: float, n: int) -> int:
    """floor(k·n), with k·n rounded to 9 decimals first so that 0.29 · 100 keeps 29, not 28."""
    return math.floor(round(k * n, 9))


def export_curated(
    out_dir: str | Path,
    demos: Sequence[ScoredDemonstrator],
    selection: Selection,
    provenance: dict,
    progress: Callable[[int], None] | None = None,
    weights: str = "score",
) -> dict:
    """Write the kept samples into the new or empty `out_dir`; returns the manifest.

    `weights` (WEIGHTS) names what curated.npz's `weights` holds per kept sample.
    `provenance` (model dir, run dir, fleet, command, ...) goes into the manifest as it is.
    `progress(n)` is called after each demonstrator's bag with the samples it holds.
    """
    from hetero_il_ros.bag_io.manifest import MANIFEST, VERSION, inside
    from hetero_il_ros.bag_io.writer import DemoBagWriter

    out = Path(out_dir)
    if out.exists() and any(out.iterdir()):
        raise FileExistsError(f"{out} is not empty: refusing to write over an export; choose a new folder")
    (out / BAGS_DIR).mkdir(parents=True)
    bags = {}
    for demo, keep in zip(demos, selection.keep, strict=True):
        if not keep.any():
            continue
        with DemoBagWriter(inside(out / BAGS_DIR, demo.demonstrator_id), demo.demonstrator_id) as writer:
            for i in np.flatnonzero(keep):
                writer.write(
                    int(demo.episodes[i]), int(demo.steps[i]), int(demo.stamps_ns[i]), demo.states[i], demo.actions[i]
                )
        bags[demo.demonstrator_id] = demo.demonstrator_id
        if progress is not None:
            progress(int(keep.sum()))
    curation = {"rule": selection.rule, "parameter": selection.parameter}
    atomic_write_text(
        out / BAGS_DIR / MANIFEST,
        yaml.safe_dump({"version": VERSION, "demonstrators": bags, "curation": curation}, sort_keys=False),
    )
    atomic_savez(out / CURATED_NPZ, _curated_arrays(demos, selection, weights))
    manifest = {
        **curation,
        "weights": weights,
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
        **provenance,
        "thresholds": _thresholds(demos, selection),
        "kept": selection.kept,
        "total": int(sum(len(d.scores) for d in demos)),
        "demonstrators": {
            d.demonstrator_id: {
                "kept": int(k.sum()),
                "total": len(d.scores),
                "alpha_hat": float(d.alpha),
                "lowest_kept_score": float(d.scores[k].min()) if k.any() else None,
                "source_bag": str(d.source_bag) if d.source_bag is not None else None,
                "curated_bag": f"{BAGS_DIR}/{d.demonstrator_id}" if k.any() else None,
            }
            for d, k in zip(demos, selection.keep, strict=True)
        },
        "files": {"arrays": CURATED_NPZ, "bags": f"{BAGS_DIR}/"},
    }
    atomic_write_text(out / MANIFEST_JSON, json.dumps(manifest, indent=2))
    return manifest


def _thresholds(demos: Sequence[ScoredDemonstrator], selection: Selection) -> dict:
    """The cut actually applied: for top-k, where the ranking fell; for a threshold, t itself."""
    kept = np.concatenate([d.scores[k] for d, k in zip(demos, selection.keep, strict=True)])
    dropped = np.concatenate([d.scores[~k] for d, k in zip(demos, selection.keep, strict=True)])
    return {
        "kept_if": f"score > {selection.parameter}" if selection.rule == "threshold" else "among the highest scores",
        "lowest_kept_score": float(kept.min()),
        "highest_dropped_score": float(dropped.max()) if len(dropped) else None,
    }


def _curated_arrays(demos: Sequence[ScoredDemonstrator], selection: Selection, weights: str) -> dict[str, np.ndarray]:
    """Kept rows in fleet order; demonstrators as an index into `demonstrator_ids` (no pickled strings)."""
    pairs = list(zip(demos, selection.keep, strict=True))
    return {
        "weights": np.concatenate([sample_weights(d, weights)[k] for d, k in pairs]),
        "states": np.concatenate([d.states[k] for d, k in pairs]).astype(np.float32),
        "actions": np.concatenate([d.actions[k] for d, k in pairs]).astype(np.float32),
        "scores": np.concatenate([d.scores[k] for d, k in pairs]).astype(np.float32),
        "demonstrator": np.concatenate([np.full(int(k.sum()), i, np.int32) for i, (_, k) in enumerate(pairs)]),
        "demonstrator_ids": np.array([d.demonstrator_id for d in demos]),
        "episode": np.concatenate([d.episodes[k] for d, k in pairs]).astype(np.uint32),
        "step": np.concatenate([d.steps[k] for d, k in pairs]).astype(np.uint32),
        "source_index": np.concatenate([d.source_index[k] for d, k in pairs]).astype(np.int64),
    }
