"""Lay hetero_il_ros into a prefix as colcon lays an ament_python package, so ROS tooling finds it there.

`ros2 pkg` and `ros2 run` look a package up through the ament index of each prefix on
AMENT_PREFIX_PATH: the marker `share/ament_index/resource_index/packages/<pkg>`,
`share/<pkg>/package.xml`, and the executables in `lib/<pkg>/`. An editable pip install puts its
console scripts in `bin/` only, so this adds the rest to the venv (scripts/setup.sh runs it after
every install): the marker and package.xml are copied, and `lib/hetero_il_ros/<script>` is a
relative symlink to `bin/<script>` for every console script of the installed distribution (the
scripts setup.py declares, as colcon installs them). Idempotent: files are rewritten only when
they differ, and links of scripts the package no longer declares are removed.

    .venv/bin/python scripts/ament_prefix.py .venv
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
from importlib.metadata import PackageNotFoundError, distribution
from pathlib import Path

PACKAGE = "hetero_il_ros"
REPO = Path(__file__).resolve().parents[1]


def console_scripts() -> list[str]:
    """The console scripts the installed distribution declares (setup.py's entry points)."""
    try:
        dist = distribution(PACKAGE)
    except PackageNotFoundError as err:
        raise SystemExit(f"ament_prefix: {PACKAGE} is not installed in {sys.prefix}; run scripts/setup.sh") from err
    return sorted(ep.name for ep in dist.entry_points if ep.group == "console_scripts")


def copy_if_changed(source: Path, target: Path) -> bool:
    if target.is_file() and not target.is_symlink() and target.read_bytes() == source.read_bytes():
        return False
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(f".{target.name}.tmp")
    shutil.copyfile(source, tmp)
    os.replace(tmp, target)  # never a half-written package.xml
    return True


def link_scripts(prefix: Path, scripts: list[str]) -> list[str]:
    """`lib/PACKAGE/<script>` -> `../../bin/<script>` for each script; stale links removed. What changed."""
    lib, bin_dir = prefix / "lib" / PACKAGE, os.path.join("..", "..", "bin")
    lib.mkdir(parents=True, exist_ok=True)
    changed = []
    for name in scripts:
        if not (prefix / "bin" / name).is_file():
            raise SystemExit(f"ament_prefix: {prefix / 'bin' / name} is missing: run scripts/setup.sh again")
        link, target = lib / name, os.path.join(bin_dir, name)
        if link.is_symlink() and os.readlink(link) == target:
            continue
        if link.exists() or link.is_symlink():
            link.unlink()
        link.symlink_to(target)
        changed.append(f"lib/{PACKAGE}/{name}")
    for entry in lib.iterdir():
        if entry.name not in scripts and entry.is_symlink() and os.readlink(entry).startswith(bin_dir):
            entry.unlink()
            changed.append(f"lib/{PACKAGE}/{entry.name} (removed)")
    return changed


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("prefix", type=Path, help="the venv (a ROS prefix: the ros-jazzy-* wheels install there)")
    prefix = parser.parse_args().prefix.resolve()
    changed = []
    marker = prefix / "share" / "ament_index" / "resource_index" / "packages" / PACKAGE
    if copy_if_changed(REPO / "resource" / PACKAGE, marker):
        changed.append(str(marker.relative_to(prefix)))
    if copy_if_changed(REPO / "package.xml", prefix / "share" / PACKAGE / "package.xml"):
        changed.append(f"share/{PACKAGE}/package.xml")
    changed += link_scripts(prefix, console_scripts())
    print(f"[setup] ament index of {PACKAGE}: {', '.join(changed) if changed else 'up to date (skipped)'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
