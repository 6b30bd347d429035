"""The files a Stage 1 run leaves behind, one layout for the CLI and the scorer node.

    <out>/model/model.safetensors, model.json   the scoring model and everything needed to trust it
    <out>/scores.npz                            scores/<demonstrator id>: f on each accepted sample
    <out>/expertise.json                        {demonstrator id: alpha_hat}
Each file is written atomically; rewriting (after an alignment flip) replaces them whole.
"""

from __future__ import annotations

import json
from pathlib import Path

from hetero_il_ros.core.atomic import atomic_savez, atomic_write_text
from hetero_il_ros.core.em import Stage1Result


def save_run(result: Stage1Result, out: str | Path, extra: dict | None = None) -> Path:
    out = Path(out)
    result.model.save(out / "model", {**result.metadata(), **(extra or {})})
    atomic_savez(out / "scores.npz", {f"scores/{i}": s for i, s in zip(result.ids, result.scores, strict=True)})
    atomic_write_text(out / "expertise.json", json.dumps(result.expertise(), indent=2))
    return out / "model"
