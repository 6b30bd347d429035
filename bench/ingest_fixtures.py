"""Bags for bench/ingest_speed.py: a fleet in our schema and generic robot bags with a known pairing.

Both are written untimed into a temporary folder. The generic bags encode the truth in the values,
so the benchmark can check the reader's result without a second reader: state k of a bag has joint j
at position 8k + j (exact in float32 up to 2M samples) and command k carries 8k, so a correctly
reordered and paired sample has states[:, j] == actions[:, 0] + j.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from hetero_il_ros.bag_io.writer import DemoBagWriter

STATE_DIM, ACTION_DIM = 11, 3  # Hopper-v5
JOINTS = ("rootz", "rooty", "thigh", "leg", "foot", "thigh_left", "leg_left", "foot_left")
PERIOD_NS = 10_000_000  # 100 Hz


def write_schema_fleet(root: Path, bags: int, samples: int, seed: int = 0) -> dict[str, int]:
    """`bags` DemoSample bags of `samples` Hopper-sized steps each (no label topic: a real fleet)."""
    root.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    counts = {}
    for b in range(bags):
        demo_id = f"op_{b}"
        states = rng.standard_normal((samples, STATE_DIM), dtype=np.float32)
        actions = rng.uniform(-1, 1, (samples, ACTION_DIM)).astype(np.float32)
        with DemoBagWriter(root / demo_id, demo_id) as w:
            for i in range(samples):
                w.write(i // 1000, i % 1000, 1_000_000_000 + 8_000_000 * i, states[i], actions[i])
        counts[demo_id] = samples
    return counts


def write_generic_bag(
    path: Path, samples: int, seed: int = 0, jitter_ns: int = 1_000_000, shuffle: bool = True
) -> None:
    """JointState on /joint_states (header stamps, joint order shuffled per message unless not
    `shuffle`) and Float64MultiArray on /command 2 ms after each state, both at 100 Hz with
    ±`jitter_ns` jitter."""
    store = get_typestore(Stores.ROS2_JAZZY)
    js, arr = store.types["sensor_msgs/msg/JointState"], store.types["std_msgs/msg/Float64MultiArray"]
    hdr, stamp = store.types["std_msgs/msg/Header"], store.types["builtin_interfaces/msg/Time"]
    layout = store.types["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0)
    rng = np.random.default_rng(seed)
    n_j = len(JOINTS)
    base = 1_000_000_000 + PERIOD_NS * np.arange(samples, dtype=np.int64)
    t_state = base + rng.integers(-jitter_ns, jitter_ns + 1, samples)
    t_action = base + 2_000_000 + rng.integers(-jitter_ns, jitter_ns + 1, samples)
    zeros = np.zeros(0)
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        cs = w.add_connection("/joint_states", js.__msgtype__, typestore=store)
        ca = w.add_connection("/command", arr.__msgtype__, typestore=store)
        for k in range(samples):
            order = rng.permutation(n_j) if shuffle else np.arange(n_j)
            pos = (8.0 * k + order).astype(np.float64)
            t = int(t_state[k])
            msg = js(
                header=hdr(stamp=stamp(sec=t // 10**9, nanosec=t % 10**9), frame_id="base"),
                name=[JOINTS[j] for j in order],
                position=pos,
                velocity=-pos,
                effort=zeros,
            )
            # the bag's receive time lags the header stamp a little, as on a real robot
            w.write(cs, t + 300_000, store.serialize_cdr(msg, js.__msgtype__))
            cmd = np.array([8.0 * k, 0.5, -0.5], np.float64)
            ta = int(t_action[k])
            w.write(ca, ta, store.serialize_cdr(arr(layout=layout, data=cmd), arr.__msgtype__))


def write_synthetic_fleet(root: Path, demonstrators: int, samples: int, seed: int = 0) -> dict[str, int]:
    """A learnable fleet (core.synthetic, Hopper-sized dims) for the scorer to train on."""
    from hetero_il_ros.core.synthetic import synthetic_fleet

    alphas = np.linspace(0.15, 0.85, demonstrators)
    dataset, _, _ = synthetic_fleet(
        alphas, samples=samples, state_dim=STATE_DIM, action_dim=ACTION_DIM, separation=6.0, seed=seed
    )
    root.mkdir(parents=True, exist_ok=True)
    for d in dataset:
        with DemoBagWriter(root / d.demonstrator_id, d.demonstrator_id) as w:
            for i in range(len(d)):
                w.write(i // 1000, i % 1000, 1_000_000_000 + 8_000_000 * i, d.states[i], d.actions[i])
    return {d.demonstrator_id: len(d) for d in dataset}


def write_manifest(path: Path, bags: dict[str, Path]) -> Path:
    """A fleet.yaml naming some of the bags: fleets of several sizes share the same bags."""
    lines = ["demonstrators:"] + [f"  {k}: {v}" for k, v in bags.items()]
    path.write_text("\n".join(lines) + "\n")
    return path
