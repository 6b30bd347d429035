"""Record a simulated fleet into bags: one per demonstrator, plus a manifest and the ground truth.

`fleet.yaml` (what ingest and the scorer read) names the bags and how to read them; the true
expertise levels and policies go to `ground_truth.yaml`. Two bag formats:
  - `schema`: our DemoSample messages, per-sample labels on each bag's evaluation topic;
  - `generic`: what a robot records, for exercising the generic path with known truth. The state
    is a sensor_msgs/JointState on STATE_TOPIC whose `position` is the whole observation vector
    (joints named obs_0, obs_1, ...; velocity and effort empty), the action a
    std_msgs/Float64MultiArray on COMMAND_TOPIC 1 ms after its state; episodes are separated by a
    1 s pause in the stamps (found again by the default `gap` episode rule), and the per-sample
    truth goes to `labels/<id>.npy`, named by fleet.yaml's `oracle_labels`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import yaml

from hetero_il_ros.bag_io.labels import write_oracle_labels
from hetero_il_ros.bag_io.manifest import MANIFEST, VERSION, inside
from hetero_il_ros.bag_io.writer import BagExistsError, DemoBagWriter
from hetero_il_ros.core.atomic import atomic_write_text
from hetero_il_ros.core.fleet_sim import LAPSE_LENGTH, Trajectories, mixture_demonstrator
from hetero_il_ros.core.operators import Policy

GROUND_TRUTH = "ground_truth.yaml"
BAG_FORMATS = ("schema", "generic")
STATE_TOPIC = "/robot/joint_states"
COMMAND_TOPIC = "/robot/command"
LABELS_DIR = "labels"
EPISODE_PAUSE_NS = 1_000_000_000
COMMAND_DELAY_NS = 1_000_000
JOINT_STATE, FLOAT64_ARRAY = "sensor_msgs/msg/JointState", "std_msgs/msg/Float64MultiArray"


def write_demonstrator_bag(path: Path, demo_id: str, traj: Trajectories, dt_ns: int, storage: str) -> None:
    """Stamps: episodes back to back, one control period apart, from t = 1 s."""
    stamp = 1_000_000_000
    with DemoBagWriter(path, demo_id, storage=storage) as writer:
        for i in range(len(traj.states)):
            writer.write(
                int(traj.episodes[i]), int(traj.steps[i]), stamp, traj.states[i], traj.actions[i], bool(traj.optimal[i])
            )
            stamp += dt_ns


class GenericBagWriter(DemoBagWriter):
    """A robot-style bag: JointState states and Float64MultiArray commands (staged and renamed like
    every bag we write)."""

    def _open_topics(self) -> None:
        self._state = self._add_topic(STATE_TOPIC, JOINT_STATE)
        self._command = self._add_topic(COMMAND_TOPIC, FLOAT64_ARRAY)
        t = self._store.types
        self._js, self._array = t[JOINT_STATE], t[FLOAT64_ARRAY]
        self._layout = t["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0)

    def write_step(self, stamp_ns: int, state: np.ndarray, action: np.ndarray) -> None:
        header = self._header(
            stamp=self._time(sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000), frame_id=self.frame_id
        )
        state = np.asarray(state, np.float64)
        names = [f"obs_{i}" for i in range(len(state))]
        msg = self._js(header=header, name=names, position=state, velocity=np.zeros(0), effort=np.zeros(0))
        self._put(self._state, stamp_ns, bytes(self._store.serialize_cdr(msg, JOINT_STATE)))
        command = self._array(layout=self._layout, data=np.asarray(action, np.float64))
        self._put(self._command, stamp_ns + COMMAND_DELAY_NS, bytes(self._store.serialize_cdr(command, FLOAT64_ARRAY)))
        self.count += 1


def write_generic_bag(path: Path, demo_id: str, traj: Trajectories, dt_ns: int, storage: str) -> None:
    """Stamps one control period apart from t = 1 s, and a pause of EPISODE_PAUSE_NS before each new episode."""
    stamp = 1_000_000_000
    with GenericBagWriter(path, demo_id, storage=storage) as writer:
        for i in range(len(traj.states)):
            if i and traj.episodes[i] != traj.episodes[i - 1]:
                stamp += EPISODE_PAUSE_NS
            writer.write_step(stamp, traj.states[i], traj.actions[i])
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
    bag_format: str = "schema",
    kinds: Sequence[str] | None = None,
) -> Path:
    """Demonstrator i uses suboptimal[i % len(suboptimal)], whose kind (fleet_sim.suboptimal_kinds), when
    given in `kinds`, ground_truth.yaml names beside its index; returns the fleet folder."""
    import gymnasium as gym

    if bag_format not in BAG_FORMATS:
        raise ValueError(f"bag_format must be one of {', '.join(BAG_FORMATS)}, got {bag_format!r}")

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
        if bag_format == "generic":
            write_generic_bag(inside(out, demo_id), demo_id, traj, dt_ns, storage)
            write_oracle_labels(out / LABELS_DIR, demo_id, traj.optimal)
        else:
            write_demonstrator_bag(inside(out, demo_id), demo_id, traj, dt_ns, storage)
        bags[demo_id] = demo_id
        truth[demo_id] = {
            "alpha": float(alpha),
            "realised_alpha": float(traj.optimal.mean()),
            "suboptimal_policy": i % len(suboptimal),
            **({"suboptimal_kind": kinds[i % len(suboptimal)]} if kinds else {}),
            "episodes": int(traj.episodes.max()) + 1,
            "complete_episode_returns": [round(r, 2) for r in traj.returns],
        }
        if progress:
            progress(i)
    env.close()
    info = {
        "bag_format": bag_format,
        "env_id": env_id,
        "samples_per_demonstrator": samples,
        "storage": storage,
        "seed": seed,
        "stochastic_actions": stochastic,
        "mixture": mode,
        **({"lapse_length": lapse_length} if mode == "lapses" else {}),
        **(describe or {}),
    }
    reading = (
        {"state_topic": [STATE_TOPIC], "action_topic": COMMAND_TOPIC, "oracle_labels": LABELS_DIR}
        if bag_format == "generic"
        else {}
    )
    manifest = {"version": VERSION, "demonstrators": bags, **reading, "recording": info}
    atomic_write_text(out / MANIFEST, yaml.safe_dump(manifest, sort_keys=False))
    atomic_write_text(out / GROUND_TRUTH, yaml.safe_dump({"demonstrators": truth, "recording": info}, sort_keys=False))
    return out
