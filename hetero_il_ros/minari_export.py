"""Curated samples as a local Minari dataset, written by minari itself, for offline-RL users.

A Minari episode needs n + 1 observations for n steps. Each run of consecutive kept steps of one
source episode becomes one episode; its last observation is the state of the step after the run
(kept or not) where the recording has it, else the run's last step is given up. What the bags do
not record is not invented: rewards are NaN (our bags carry no reward: recompute them in the env if
needed), and every episode ends truncated, not terminated (a cut, or the recording's end). Each
step's score, weight and operator α̂ ride along in the episode's infos (one per observation: the
final observation repeats the last step's). The env spec is the gymnasium task's, so
`dataset.recover_environment()` makes the env to play against.

Load with: MINARI_DATASETS_PATH=OUT/minari python -c "import minari; minari.load_dataset('hetero_il/NAME-v0')"
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Sequence
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from hetero_il_ros.app.settings import unregistered_task
from hetero_il_ros.curation import ScoredDemonstrator, Selection, kept_runs, sample_weights

MINARI_DIR = "minari"


class MinariExportError(ValueError):
    """The Minari export could not be written; the message says why and what to do."""


def dataset_id_for(name: str) -> str:
    """Minari ids are namespace/name-vN: the export folder's name, made id-safe."""
    name = "".join(c if c.isalnum() else "-" for c in name).strip("-") or "curated"
    return f"hetero_il/{name}-v0"


@contextmanager
def _datasets_path(path: Path):
    """Minari finds its datasets through MINARI_DATASETS_PATH only: point it at `path` while writing."""
    before = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(path.resolve())  # minari mangles relative ones
    try:
        yield
    finally:
        if before is None:
            os.environ.pop("MINARI_DATASETS_PATH")
        else:
            os.environ["MINARI_DATASETS_PATH"] = before


def episode_buffers(demos: Sequence[ScoredDemonstrator], selection: Selection, weights: str) -> list:
    """One minari EpisodeBuffer per run of consecutive kept steps that has a next observation."""
    from minari.data_collector.episode_buffer import EpisodeBuffer

    buffers = []
    for d, keep in zip(demos, selection.keep, strict=True):
        w = sample_weights(d, weights)
        index = {(int(e), int(s)): i for i, (e, s) in enumerate(zip(d.episodes, d.steps, strict=True))}
        for rows in kept_runs(d, keep):
            following = index.get((int(d.episodes[rows[-1]]), int(d.steps[rows[-1]]) + 1))
            if following is None:  # the recording ends here: its last step has no next state
                following, rows = int(rows[-1]), rows[:-1]
                if not len(rows):
                    continue
            n = len(rows)
            per_obs = np.r_[rows, rows[-1]]  # infos: one per observation
            buffers.append(
                EpisodeBuffer(
                    id=len(buffers),
                    observations=np.vstack([d.states[rows], d.states[following][None]]).astype(np.float32),
                    actions=d.actions[rows].astype(np.float32),
                    rewards=np.full(n, np.nan),
                    terminations=np.zeros(n, bool),
                    truncations=np.r_[np.zeros(n - 1, bool), True],
                    infos={
                        "score": d.scores[per_obs].astype(np.float32),
                        "weight": w[per_obs].astype(np.float32),
                        "operator_alpha": np.full(n + 1, d.alpha, np.float32),
                        "source_episode": np.full(n + 1, int(d.episodes[rows[0]]), np.int64),
                        "step": d.steps[per_obs].astype(np.int64),
                    },
                )
            )
    return buffers


def export_minari(
    out: Path,
    demos: Sequence[ScoredDemonstrator],
    selection: Selection,
    weights: str,
    env_id: str,
    name: str,
    description: str,
) -> str:
    """Write OUT/minari/<dataset id> (`name`: the export's final folder name); returns the dataset id."""
    import gymnasium as gym
    import minari

    if why := unregistered_task(env_id):
        raise MinariExportError(f"--env {env_id!r} {why}")
    buffers = episode_buffers(demos, selection, weights)
    if not buffers:
        raise MinariExportError("no kept run of steps has a next observation: keep more samples (a larger --top-k)")
    spec = gym.spec(env_id)
    env = gym.make(spec)
    try:
        dims = (env.observation_space.shape, env.action_space.shape)
        if dims != (buffers[0].observations.shape[1:], buffers[0].actions.shape[1:]):
            raise MinariExportError(
                f"{env_id} has observations {dims[0]} and actions {dims[1]}, the fleet "
                f"{buffers[0].observations.shape[1:]} and {buffers[0].actions.shape[1:]}: not this task's fleet"
            )
    finally:
        env.close()
    dataset_id = dataset_id_for(name)
    with _datasets_path(out / MINARI_DIR), warnings.catch_warnings():
        # minari recommends a code link and an e-mail address for published datasets; a local export has neither
        warnings.filterwarnings("ignore", message=r"`(code_permalink|author_email)` is set to None")
        minari.create_dataset_from_buffers(
            dataset_id,
            buffers,
            env=spec,
            eval_env=spec,
            description=description,
            algorithm_name="hetero_il curation",
            author="hetero-il export",
            data_format="hdf5",
        )
    return dataset_id
