"""Curated samples as a LeRobotDataset (v3), written by lerobot itself in lerobot's own environment.

Why a second environment: lerobot 0.4.4 pins torch < 2.11 and its dataset module imports
torchvision, whose only builds on the package registry link a CUDA torch; neither can share our
venv (torch 2.13 CPU). Writing the v3 layout ourselves with pyarrow would drift whenever lerobot
changes it, and `lerobot-dataset` (a third-party copy) imports torchvision too. So
`scripts/setup_lerobot.sh` builds `.venv-lerobot` once, and the export hands it plain arrays
(an npz without pickles and a JSON spec) for `lerobot_writer.py` to write with `LeRobotDataset.create`,
`add_frame` and `save_episode`.

What lands in OUT/lerobot: one LeRobot episode per run of consecutive kept steps of one source
episode (policies such as ACT read action chunks over consecutive frames: a cut inside an episode
must not be papered over), features `observation.state`, `action`, `score`, `weight`,
`operator_alpha`, `operator_index`; fps from the bag stamps; and `meta/hetero_il.json`: per
LeRobot episode its operator, α̂ with its interval, source episode and first step, plus the run's
trust verdict.
"""

from __future__ import annotations

import json
import os
import subprocess
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from hetero_il_ros.core.atomic import atomic_savez, atomic_write_text
from hetero_il_ros.curation import ScoredDemonstrator, Selection, kept_runs, sample_weights

LEROBOT_DIR = "lerobot"
SIDECAR = "meta/hetero_il.json"
PYTHON_ENV = "HETERO_IL_LEROBOT_PYTHON"  # overrides the default environment's interpreter
WRITER = Path(__file__).with_name("lerobot_writer.py")


class LeRobotExportError(ValueError):
    """The LeRobot export could not be written; the message says why and what to do."""


def lerobot_python() -> Path:
    """The interpreter of lerobot's environment: $HETERO_IL_LEROBOT_PYTHON, else the checkout's .venv-lerobot."""
    if os.environ.get(PYTHON_ENV):
        return Path(os.environ[PYTHON_ENV])
    return Path(__file__).resolve().parents[1] / ".venv-lerobot" / "bin" / "python"


def fps_of(demos: Sequence[ScoredDemonstrator]) -> int:
    """Frames per second from the median stamp difference of consecutive steps (lerobot takes an integer)."""
    gaps = []
    for d in demos:
        order = np.lexsort((d.steps, d.episodes))
        ep, st, t = d.episodes[order], d.steps[order].astype(np.int64), d.stamps_ns[order].astype(np.int64)
        consecutive = (ep[1:] == ep[:-1]) & (st[1:] == st[:-1] + 1)
        gaps.append(np.diff(t)[consecutive])
    gaps = np.concatenate(gaps)
    gaps = gaps[gaps > 0]
    if not len(gaps):
        raise LeRobotExportError("the bags' stamps do not advance between consecutive steps: no frame rate to give")
    return max(1, round(1e9 / float(np.median(gaps))))


def export_lerobot(
    out: Path,
    demos: Sequence[ScoredDemonstrator],
    selection: Selection,
    weights: str,
    trust: dict,
    names: dict[str, list[str] | None],
    name: str,
    progress: Callable[[int], None] | None = None,
) -> dict:
    """Write OUT/lerobot (OUT exists and is empty of it); returns the sidecar written beside lerobot's meta.

    `trust`: per demonstrator id {low, high} and the verdict (trust.json's content); `names`: the
    state and action dimension names for lerobot's features (None: unnamed); `name`: the export's
    final folder name (the dataset's repo_id is hetero_il/<name>)."""
    python = lerobot_python()
    if not python.is_file():
        raise LeRobotExportError(
            f"lerobot's environment is not set up ({python} not found): run `make lerobot-env` "
            f"(scripts/setup_lerobot.sh, a few minutes, once) or point {PYTHON_ENV} at a python with lerobot 0.4.4"
        )
    ids = [d.demonstrator_id for d in demos]
    columns: dict[str, list[np.ndarray]] = {k: [] for k in ("observation.state", "action", "score", "weight")}
    columns |= {"operator_alpha": [], "operator_index": [], "episode": []}
    episodes = []
    for i, (d, keep) in enumerate(zip(demos, selection.keep, strict=True)):
        w = sample_weights(d, weights)
        for rows in kept_runs(d, keep):
            columns["observation.state"].append(d.states[rows])
            columns["action"].append(d.actions[rows])
            columns["score"].append(d.scores[rows])
            columns["weight"].append(w[rows])
            columns["operator_alpha"].append(np.full(len(rows), d.alpha, np.float32))
            columns["operator_index"].append(np.full(len(rows), i, np.int64))
            columns["episode"].append(np.full(len(rows), len(episodes), np.int64))
            low, high = trust["intervals"][d.demonstrator_id]
            episodes.append(
                {
                    "episode_index": len(episodes),
                    "operator": d.demonstrator_id,
                    "alpha_hat": d.alpha,
                    "alpha_interval": [low, high],
                    "source_episode": int(d.episodes[rows[0]]),
                    "first_step": int(d.steps[rows[0]]),
                    "frames": len(rows),
                    "mean_score": float(d.scores[rows].mean()),
                }
            )
    frames = {k: np.concatenate(v) for k, v in columns.items()}
    dims = {"observation.state": frames["observation.state"].shape[1], "action": frames["action"].shape[1]}
    spec = {
        "repo_id": f"hetero_il/{name}",
        "fps": fps_of(demos),
        "task": "demonstration",
        "robot_type": None,
        "names": {k: names.get(k) or [f"{k.split('.')[-1]}_{j}" for j in range(n)] for k, n in dims.items()},
    }
    work = out / ".lerobot-input"
    work.mkdir()
    atomic_savez(work / "frames.npz", frames)
    atomic_write_text(work / "spec.json", json.dumps(spec))
    command = [str(python), str(WRITER), str(work / "frames.npz"), str(work / "spec.json"), str(out / LEROBOT_DIR)]
    with subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) as proc:
        for line in proc.stdout:
            if line.startswith("episode ") and progress is not None:
                progress(1)
        err = proc.stderr.read()
    if proc.returncode != 0:
        tail = "\n".join(err.strip().splitlines()[-15:])
        raise LeRobotExportError(f"lerobot's writer ({python}) failed with exit code {proc.returncode}:\n{tail}")
    for f in work.iterdir():
        f.unlink()
    work.rmdir()
    sidecar = {
        "operators": ids,
        "weights": weights,
        "trusted": trust["trusted"],
        "trust_reasons": trust["reasons"],
        "trust_cautions": trust.get("cautions", []),  # none in runs written before cautions existed
        "interval_level": trust["level"],
        "fps": spec["fps"],
        "episodes": episodes,
    }
    atomic_write_text(out / LEROBOT_DIR / SIDECAR, json.dumps(sidecar, indent=2))
    return sidecar
