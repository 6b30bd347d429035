"""The files a Stage 1 run leaves behind, one layout for the CLI and the scorer node.

    <out>/model/model.safetensors, model.json   the scoring model and everything needed to trust it
    <out>/scores.npz                            scores/<demonstrator id>: f on each accepted sample;
                                                episodes/<demonstrator id>: that sample's episode
    <out>/expertise.json                        {trusted, alpha: {demonstrator id: alpha_hat}}
    <out>/trust.json                            can α̂ be acted on: {trusted, reasons, level, model,
                                                intervals: {demonstrator id: [low, high]}}
    <out>/fleet.json                            the fleet read: bags, settings, skipped bags and why
Each file is written atomically; rewriting (after an alignment flip) replaces them whole.
expertise.json carries the verdict beside α̂, so a script that reads only the estimates cannot miss
that they are untrusted; why, and each operator's interval, are in trust.json.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from hetero_il_ros.core.atomic import atomic_savez, atomic_write_text
from hetero_il_ros.core.trust import Trust

if TYPE_CHECKING:
    from hetero_il_ros.core.dataset import FleetDataset
    from hetero_il_ros.core.em import Stage1Result

FLEET_JSON, EXPERTISE_JSON, TRUST_JSON = "fleet.json", "expertise.json", "trust.json"


def trust_document(result: Stage1Result, trust: Trust) -> dict:
    """trust.json's content: Trust.summary() with its bounds keyed by demonstrator id, and the model."""
    doc = trust.summary()
    bounds = zip(result.ids, doc.pop("low"), doc.pop("high"), strict=True)
    return {**doc, "model": result.config.model, "intervals": {i: [lo, hi] for i, lo, hi in bounds}}


def read_trust(path: Path, ids: list[str]) -> tuple[Trust, float]:
    """trust.json as a Trust aligned with `ids`, and its interval level; ValueError/KeyError when malformed.
    A run written before cautions or margins existed has none."""
    doc = json.loads(path.read_text())
    bounds = np.array([doc["intervals"][i] for i in ids], dtype=np.float64).reshape(len(ids), 2)
    cautions = tuple(map(str, doc.get("cautions", [])))
    margin = float(doc.get("margin", 0.0))
    trust = Trust(bool(doc["trusted"]), tuple(map(str, doc["reasons"])), bounds[:, 0], bounds[:, 1], cautions, margin)
    return trust, float(doc["level"])


def save_run(
    result: Stage1Result,
    out: str | Path,
    extra: dict | None = None,
    dataset: FleetDataset | None = None,
    fleet: dict | None = None,
    *,
    trust: Trust,
) -> Path:
    """`trust`: assess(result, dataset), so it matches what is published; `dataset` (the one fitted) adds
    each sample's episode; `fleet` (FleetRead.description()) fleet.json. Returns the model folder."""
    out = Path(out)
    result.model.save(out / "model", {**result.metadata(), **(extra or {})})
    arrays = {f"scores/{i}": s for i, s in zip(result.ids, result.scores, strict=True)}
    if dataset is not None and dataset.has_episodes:
        arrays |= {f"episodes/{d.demonstrator_id}": d.episodes for d in dataset}
    atomic_savez(out / "scores.npz", arrays)
    expertise = {"trusted": trust.trusted, "cautions": list(trust.cautions), "alpha": result.expertise()}
    atomic_write_text(out / EXPERTISE_JSON, json.dumps(expertise, indent=2))
    atomic_write_text(out / TRUST_JSON, json.dumps(trust_document(result, trust), indent=2))
    if fleet is not None:
        atomic_write_text(out / FLEET_JSON, json.dumps(fleet, indent=2))
    return out / "model"
