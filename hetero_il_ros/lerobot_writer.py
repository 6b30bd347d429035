"""Write a LeRobotDataset with lerobot's own writer; run by `hetero-il export --format lerobot`.

This file runs inside lerobot's environment (scripts/setup_lerobot.sh), not ours: lerobot pins a
torch that ours cannot share, so the export hands it plain arrays and this script, which imports
only numpy and lerobot, writes them. Invoked as

    <lerobot python> lerobot_writer.py FRAMES.npz SPEC.json OUT

FRAMES.npz (no pickled objects): per frame `observation.state`, `action`, `score`, `weight`,
`operator_alpha`, `operator_index`, and `episode` (consecutive frames of one episode are
consecutive rows). SPEC.json: repo_id, fps, task, robot_type, names of the state and action
dimensions. OUT must not exist. Prints one line per episode written ("episode i/n") for progress.
"""

from __future__ import annotations

import itertools
import json
import sys
from pathlib import Path

import numpy as np

VECTOR_FEATURES = ("observation.state", "action")
SCALAR_FEATURES = {"score": "float32", "weight": "float32", "operator_alpha": "float32", "operator_index": "int64"}


def features(frames: dict[str, np.ndarray], spec: dict) -> dict:
    """lerobot's feature description: the two vectors with their dimension names, then one-element scalars."""
    out = {
        key: {"dtype": "float32", "shape": (frames[key].shape[1],), "names": spec["names"][key]}
        for key in VECTOR_FEATURES
    }
    out |= {key: {"dtype": dtype, "shape": (1,), "names": None} for key, dtype in SCALAR_FEATURES.items()}
    return out


def write(frames_path: Path, spec_path: Path, out: Path) -> int:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    with np.load(frames_path, allow_pickle=False) as npz:
        frames = {k: npz[k] for k in npz.files}
    spec = json.loads(spec_path.read_text())
    dataset = LeRobotDataset.create(
        repo_id=spec["repo_id"],
        fps=int(spec["fps"]),
        features=features(frames, spec),
        root=out,
        robot_type=spec.get("robot_type"),
        use_videos=False,
    )
    starts = np.flatnonzero(np.r_[True, frames["episode"][1:] != frames["episode"][:-1]])
    bounds = np.r_[starts, len(frames["episode"])]
    for n, (a, b) in enumerate(itertools.pairwise(bounds)):
        for row in range(a, b):
            frame = {key: frames[key][row].astype(np.float32) for key in VECTOR_FEATURES}
            frame |= {key: np.array([frames[key][row]], dtype=dtype) for key, dtype in SCALAR_FEATURES.items()}
            dataset.add_frame({**frame, "task": spec["task"]})
        dataset.save_episode()
        print(f"episode {n + 1}/{len(starts)}", flush=True)
    dataset.finalize()
    return 0


if __name__ == "__main__":
    if len(sys.argv) != 4:
        sys.exit(__doc__)
    sys.exit(write(Path(sys.argv[1]), Path(sys.argv[2]), Path(sys.argv[3])))
