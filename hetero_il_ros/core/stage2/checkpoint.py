"""Checkpoint directories that appear whole or not at all, and the random state that makes resume exact.

Layout under a run's root:
    latest             name of the newest complete checkpoint (replaced atomically, last)
    iter_0007/         one iteration's checkpoint, written under a temporary name and renamed into place:
                       state.json, arrays.npz, f/ and SAC's sac.safetensors, sac.json, replay.npz
                       (sac_state.py); nothing in it is pickled
    policies/          the actor after every iteration (small; pick the best evaluated one, not the last)
Older iter_* directories are removed once `latest` points past them.
"""

from __future__ import annotations

import random
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from hetero_il_ros.core.atomic import atomic_write_text

LATEST = "latest"


def checkpoint_name(iteration: int) -> str:
    return f"iter_{iteration:04d}"


def write_checkpoint(root: str | Path, name: str, write: Callable[[Path], None]) -> Path:
    """`write(tmp_dir)` fills a fresh directory; it is renamed to root/name and `latest` pointed at it."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    target = root / name
    tmp = Path(tempfile.mkdtemp(dir=root, prefix=f".{name}.", suffix=".tmp"))
    try:
        write(tmp)
        tmp.chmod(root.stat().st_mode & 0o777)  # mkdtemp makes 0700; a checkpoint is shared like its root
        if target.exists():  # left by a run that died before pointing `latest` at it
            shutil.rmtree(target)
        tmp.rename(target)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    atomic_write_text(root / LATEST, name)
    for old in root.glob("iter_*"):
        if old.name != name:
            shutil.rmtree(old, ignore_errors=True)
    return target


def latest_checkpoint(root: str | Path) -> Path:
    pointer = Path(root) / LATEST
    if not pointer.is_file():
        raise FileNotFoundError(f"no Stage 2 checkpoint in {root}: {LATEST} is missing")
    return Path(root) / pointer.read_text().strip()


def capture_rng(trainer_rng: np.random.Generator) -> tuple[dict, torch.Tensor]:
    """Every random stream a Stage 2 iteration draws from: SB3's global numpy (replay sampling), python's,
    the trainer's own generator (f minibatches, mixup λ) as JSON-able values, and torch's (SAC's actions).

    SB3's action-space generator is not needed: it draws only the warm-up actions, all of which
    are taken before the first checkpoint. The env is reseeded every iteration (see trainer.py)."""
    np_state = np.random.get_state(legacy=False)
    py_version, py_state, py_gauss = random.getstate()
    state = {
        "numpy_global": {**np_state, "state": {**np_state["state"], "key": np_state["state"]["key"].tolist()}},
        "python": [py_version, list(py_state), py_gauss],
        "trainer": trainer_rng.bit_generator.state,
    }
    return state, torch.get_rng_state()


def restore_rng(state: dict, torch_state: torch.Tensor, trainer_rng: np.random.Generator) -> None:
    g = state["numpy_global"]
    np.random.set_state({**g, "state": {**g["state"], "key": np.asarray(g["state"]["key"], np.uint32)}})
    version, py_state, gauss = state["python"]
    random.setstate((version, tuple(py_state), gauss))
    trainer_rng.bit_generator.state = state["trainer"]
    torch.set_rng_state(torch_state)
