"""The ingest node with the bag readers' fast paths switched off: rosbags' message iterator and
deserialiser, as before issue 6. bench/ingest_speed.py runs it as the in-run baseline.

    .venv/bin/python bench/ingest_rosbags_path.py --ros-args -p fleet:=FLEET
"""

from __future__ import annotations

from hetero_il_ros.bag_io import bag_source, generic, reader


def rosbags_only() -> None:
    """Route every read through rosbags (the fallback the fast paths keep for other storages)."""
    reader.single_mcap = lambda path: None
    bag_source.single_mcap = lambda path: None
    generic.FAST_DECODE = False


if __name__ == "__main__":
    rosbags_only()
    from hetero_il_ros.nodes import ingest

    raise SystemExit(ingest.main())
