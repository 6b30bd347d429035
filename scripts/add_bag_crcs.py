"""Rewrite recording bags (ours, written by rosbags' CRC-less MCAP writer) as CRC'd MCAP, message for message.

    python scripts/add_bag_crcs.py BAG_DIR [BAG_DIR ...]

Every message keeps its bytes and log time; each bag is written beside the original, checked to
decode to identical samples and labels, and only then swapped in (the original is kept as
BAG_DIR.orig until the swap has succeeded). Used once on bags/default_fleet.
"""

from __future__ import annotations

import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

from hetero_il_ros.bag_io.fastpath import scan_mcap, single_mcap
from hetero_il_ros.bag_io.reader import read_demo_bag, read_labels
from hetero_il_ros.bag_io.topics import LABEL_TOPIC, SAMPLE_TOPIC
from hetero_il_ros.bag_io.writer import DemoBagWriter
from hetero_il_ros.msg_schemas import DEMO_SAMPLE, typestore


def rewrite(bag: Path) -> None:
    scan = scan_mcap(single_mcap(bag), (SAMPLE_TOPIC, LABEL_TOPIC))
    if scan is None or scan.losses:
        raise SystemExit(f"{bag}: not an intact single-file MCAP bag; not rewritten")
    staging = Path(tempfile.mkdtemp(dir=bag.parent, prefix=f".{bag.name}."))
    new = staging / bag.name
    samples, labels = scan.found[SAMPLE_TOPIC], scan.found[LABEL_TOPIC]
    first = typestore().deserialize_cdr(samples[0][0], DEMO_SAMPLE)
    with DemoBagWriter(new, first.demonstrator_id, frame_id=first.header.frame_id) as w:
        label_at = dict(zip(labels[1], labels[0], strict=True))
        for raw, stamp in zip(samples[0], samples[1], strict=True):
            w.write_raw(stamp, raw, label_at.get(stamp))  # the recorded bytes themselves
    before, after = read_demo_bag(bag), read_demo_bag(new)
    for field in ("states", "actions", "episodes", "steps", "stamps_ns"):
        np.testing.assert_array_equal(getattr(before, field), getattr(after, field))
    for a, b in zip(read_labels(bag), read_labels(new), strict=True):
        np.testing.assert_array_equal(a, b)
    assert after.problems == [] and after.demonstrator_id == before.demonstrator_id
    bag.rename(bag.with_name(bag.name + ".orig"))
    new.rename(bag)
    shutil.rmtree(bag.with_name(bag.name + ".orig"))
    staging.rmdir()
    print(f"{bag}: {len(after)} samples, identical, now with chunk and data CRCs")


if __name__ == "__main__":
    for arg in sys.argv[1:]:
        rewrite(Path(arg))
