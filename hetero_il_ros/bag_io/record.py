"""Record a simulated fleet into bags: one per demonstrator, plus a manifest and the ground truth.

`fleet.yaml` (what ingest and the scorer read) names only the bags; the true expertise levels and
policies go to `ground_truth.yaml`, and per-sample labels to each bag's evaluation topic.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import yaml

from hetero_il_ros.bag_io.fleet import MANIFEST
from hetero_il_ros.bag_io.writer import BagExistsError, DemoBagWriter
from hetero_il_ros.core.atomic import atomic_write_text
from hetero_il_ros.core.fleet_sim import LAPSE_LENGTH, Trajectories, mixture_demonstrator
from hetero_il_ros.core.operators import Policy

GROUND_TRUTH = "ground_truth.yaml"


def write_demonstrator_bag(path: Path, demo_id: str, traj: Trajectories, dt_ns: int, storage: str) -> None:
    """Stamps: episodes back to back, one control period apart, from t = 1 s."""
    stamp = 1_000_000_000
    with DemoBagWriter(path, demo_id, storage=storage) as writer:
        for i in range(len(traj.states)):
            writer.write(
                int(traj.episodes[i]), int(traj.steps[i]), stamp, traj.states[i], traj.actions[i], bool(traj.optimal[i])
            )
            stamp += dt_ns


def record_fleet(
    env_id: str,
    optimal: Policy,
    suboptimal: Sequence[Policy],
    alphas: Sequence[float],
    samples: int,
    out_dir: str | Path,
    storage: str = "mcap",
    seed: int = 0,
    stochastic: bool = False,
    mode: str = "separate",
    lapse_length: float = LAPSE_LENGTH,
    describe: dict | None = None,
    progress: Callable[[int], None] | None = None,
) -> Path:
    """Demonstrator i uses suboptimal[i % len(suboptimal)]; returns the fleet folder."""
    import gymnasium as gym

    out = Path(out_dir)
    if out.exists() and any(out.iterdir()):
        raise BagExistsError(f"{out} exists and is not empty: refusing to write over recordings; choose a new folder")
    out.mkdir(parents=True, exist_ok=True)
    env = gym.make(env_id)
    dt_ns = round(env.unwrapped.dt * 1e9)
    rng = np.random.default_rng(seed)
    bags, truth = {}, {}
    for i, alpha in enumerate(alphas):
        demo_id = f"demonstrator_{i}"
        traj = mixture_demonstrator(
            env,
            optimal,
            suboptimal[i % len(suboptimal)],
            float(alpha),
            samples,
            rng,
            seed=seed * 1_000_000 + i * 10_000,
            stochastic=stochastic,
            mode=mode,
            lapse_length=lapse_length,
        )
        write_demonstrator_bag(out / demo_id, demo_id, traj, dt_ns, storage)
        bags[demo_id] = demo_id
        truth[demo_id] = {
            "alpha": float(alpha),
            "realised_alpha": float(traj.optimal.mean()),
            "suboptimal_policy": i % len(suboptimal),
            "episodes": int(traj.episodes.max()) + 1,
            "complete_episode_returns": [round(r, 2) for r in traj.returns],
        }
        if progress:
            progress(i)
    env.close()
    info = {
        "env_id": env_id,
        "samples_per_demonstrator": samples,
        "storage": storage,
        "seed": seed,
        "stochastic_actions": stochastic,
        "mixture": mode,
        **({"lapse_length": lapse_length} if mode == "lapses" else {}),
        **(describe or {}),
    }
    atomic_write_text(out / MANIFEST, yaml.safe_dump({"demonstrators": bags, "recording": info}, sort_keys=False))
    atomic_write_text(out / GROUND_TRUTH, yaml.safe_dump({"demonstrators": truth, "recording": info}, sort_keys=False))
    return out
