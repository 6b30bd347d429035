"""Writing one demonstrator's recording as a rosbag2 bag in the recording schema.

The bag is written under a hidden temporary name and renamed into place when complete, so a
crash never leaves a half-written bag under the final name, and an existing path is refused:
nothing ever writes over a recording.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from types import TracebackType

import numpy as np
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.rosbag2.writer import CompressionFormat, CompressionMode

from hetero_il_ros.bag_io.topics import LABEL_TOPIC, SAMPLE_TOPIC
from hetero_il_ros.msg_schemas import DEMO_SAMPLE, OPTIMALITY_LABEL, typestore

STORAGES = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}


class BagExistsError(FileExistsError):
    pass


class DemoBagWriter:
    """Context manager: `with DemoBagWriter(path, "op_3") as w: w.write(...)`."""

    def __init__(self, path: str | Path, demonstrator_id: str, storage: str = "mcap", frame_id: str = "world"):
        if storage not in STORAGES:
            raise ValueError(f"storage must be one of {sorted(STORAGES)}, got {storage!r}")
        self.path = Path(path)
        if self.path.exists():
            raise BagExistsError(f"{self.path} already exists: refusing to write over a recording; choose a new path")
        self.demonstrator_id = demonstrator_id
        self.frame_id = frame_id
        # a hidden staging folder beside the target; the bag inside already has its final name, so
        # the storage files rosbag2 names after it need no renaming
        self._staging = self.path.parent / f".{self.path.name}.partial"
        shutil.rmtree(self._staging, ignore_errors=True)
        self._staging.mkdir(parents=True)
        self._tmp = self._staging / self.path.name
        self._store = typestore()
        self._writer = Writer(self._tmp, version=9, storage_plugin=STORAGES[storage])
        if storage == "mcap":
            self._writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        self._sample_cls = self._store.types[DEMO_SAMPLE]
        self._label_cls = self._store.types[OPTIMALITY_LABEL]
        self._header = self._store.types["std_msgs/msg/Header"]
        self._time = self._store.types["builtin_interfaces/msg/Time"]
        self.count = 0

    def __enter__(self) -> DemoBagWriter:
        self._writer.open()
        self._samples = self._writer.add_connection(SAMPLE_TOPIC, DEMO_SAMPLE, typestore=self._store)
        self._labels = self._writer.add_connection(LABEL_TOPIC, OPTIMALITY_LABEL, typestore=self._store)
        return self

    def write(
        self, episode: int, step: int, stamp_ns: int, state: np.ndarray, action: np.ndarray, optimal: bool | None = None
    ) -> None:
        """One step; `optimal` (ground truth, simulated fleets only) goes to the evaluation topic."""
        header = self._header(
            stamp=self._time(sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000), frame_id=self.frame_id
        )
        msg = self._sample_cls(
            header=header,
            demonstrator_id=self.demonstrator_id,
            episode=episode,
            step=step,
            state=np.asarray(state, np.float32),
            action=np.asarray(action, np.float32),
        )
        self._writer.write(self._samples, stamp_ns, self._store.serialize_cdr(msg, DEMO_SAMPLE))
        if optimal is not None:
            label = self._label_cls(
                header=header, demonstrator_id=self.demonstrator_id, episode=episode, step=step, optimal=bool(optimal)
            )
            self._writer.write(self._labels, stamp_ns, self._store.serialize_cdr(label, OPTIMALITY_LABEL))
        self.count += 1

    def __exit__(self, exc_type: type | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        self._writer.close()
        if exc_type is None:
            self._tmp.rename(self.path)
        shutil.rmtree(self._staging, ignore_errors=True)
