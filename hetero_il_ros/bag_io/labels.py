"""Oracle labels for any fleet: a folder of `<demonstrator id>.npy`, one bool per sample in time order.

For simulated fleets in generic formats (`hetero-il record --bag-format generic` writes them) and for
hand-labelled real ones. The samples are the demonstrator's paired samples as the fleet reads them
(all its bags, in the order the fleet lists them), before NaN/inf rows are dropped. Loaded with
`allow_pickle=False`: nothing we load is unpickled.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hetero_il_ros.bag_io.manifest import ManifestError, inside
from hetero_il_ros.core.atomic import atomic_write
from hetero_il_ros.core.dataset import GroundTruth


def labels_file(folder: Path, demo_id: str) -> Path:
    return inside(folder, f"{demo_id}.npy")


def load_oracle_labels(folder: str | Path, sizes: dict[str, int]) -> GroundTruth:
    """Every demonstrator's labels, checked against its number of samples."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ManifestError(f"oracle labels folder {folder} does not exist")
    labels = {}
    for demo_id, n in sizes.items():
        path = labels_file(folder, demo_id)
        if not path.is_file():
            raise ManifestError(f"{path}: no oracle labels for demonstrator {demo_id!r} (expected {n} bools)")
        try:
            values = np.load(path, allow_pickle=False)
        except (ValueError, OSError) as err:
            raise ManifestError(f"{path}: not a numpy .npy file of bools ({type(err).__name__}: {err})") from err
        if values.dtype != np.bool_ or values.ndim != 1:
            raise ManifestError(f"{path}: expected a 1-D array of bools, got {values.dtype} of shape {values.shape}")
        if len(values) != n:
            raise ManifestError(
                f"{path}: {len(values)} labels, but demonstrator {demo_id!r} has {n} samples in its bags: "
                "one label per paired sample, in time order (were the bags or the pairing settings changed?)"
            )
        labels[demo_id] = values
    return GroundTruth(labels, {k: float(v.mean()) for k, v in labels.items()})


def write_oracle_labels(folder: Path, demo_id: str, optimal: np.ndarray) -> Path:
    path = labels_file(folder, demo_id)
    folder.mkdir(parents=True, exist_ok=True)
    values = np.asarray(optimal, bool)

    def write(tmp: str) -> None:
        with open(tmp, "wb") as fh:  # a file object: np.save would add .npy to a bare path
            np.save(fh, values, allow_pickle=False)

    return atomic_write(path, write)
