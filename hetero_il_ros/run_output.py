"""The files a Stage 1 run leaves behind, one layout for the CLI and the scorer node.

    <out>/model/model.safetensors, model.json   the scoring model and everything needed to trust it
    <out>/scores.npz                            scores/<demonstrator id>: f on each accepted sample;
                                                episodes/<demonstrator id>: that sample's episode
    <out>/expertise.json                        {demonstrator id: alpha_hat}
    <out>/fleet.json                            the fleet read: bags, settings, skipped bags and why
Each file is written atomically; rewriting (after an alignment flip) replaces them whole.
"""

from __future__ import annotations

import json
from pathlib import Path

from hetero_il_ros.core.atomic import atomic_savez, atomic_write_text
from hetero_il_ros.core.dataset import FleetDataset
from hetero_il_ros.core.em import Stage1Result

FLEET_JSON = "fleet.json"


def save_run(
    result: Stage1Result,
    out: str | Path,
    extra: dict | None = None,
    dataset: FleetDataset | None = None,
    fleet: dict | None = None,
) -> Path:
    """`dataset` (the one fitted) adds each sample's episode; `fleet` (FleetRead.description()) fleet.json."""
    out = Path(out)
    result.model.save(out / "model", {**result.metadata(), **(extra or {})})
    arrays = {f"scores/{i}": s for i, s in zip(result.ids, result.scores, strict=True)}
    if dataset is not None and dataset.has_episodes:
        arrays |= {f"episodes/{d.demonstrator_id}": d.episodes for d in dataset}
    atomic_savez(out / "scores.npz", arrays)
    atomic_write_text(out / "expertise.json", json.dumps(result.expertise(), indent=2))
    if fleet is not None:
        atomic_write_text(out / FLEET_JSON, json.dumps(fleet, indent=2))
    return out / "model"
