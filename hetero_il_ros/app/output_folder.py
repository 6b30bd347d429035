"""The folder a job writes, taken once for every writer: `score`, `pipeline`, the scorer and the trainer.

Taking it means three refusals before anything is made: a folder that lies among the recordings the
job reads (a run's files would mix with the bags, and a folder of bags read without fleet.yaml takes
any sub-folder holding a bag for a demonstrator), a path that is a file, and a folder another live
process writes (core/folder_lock.py). All three end as one `OutputFolderError`, whose message says
which folder, why, and what to do; a command exits with it as a usage error, a node as a failure to
start. `refuse_out_in_fleet` is the first refusal alone, for the commands that write one new file or
folder and take no lock (`export`, `report`).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from hetero_il_ros.bag_io.fleet_options import given_in_args
from hetero_il_ros.bag_io.manifest import OutputInFleetError, refuse_output_in_fleet
from hetero_il_ros.core.folder_lock import FolderInUseError, FolderLock


class OutputFolderError(ValueError):
    """The folder cannot be this job's: it lies in the fleet, is a file, is held, or cannot be made."""


def take_output_folder(
    folder: str | Path, holder: str, what: str, fleet: str | Path = "", given: dict[str, Any] | None = None
) -> FolderLock:
    """The lock on `folder` (made if missing), held until released or the process ends.

    `holder` names this job in the lock file (a refused second writer is told it); `what` is how the
    user gave the folder (`--out`, `output_dir`), so the error names the flag or parameter to change;
    `fleet` and `given` (its fleet options), when the job reads a recorded fleet, are what it must not
    write into. OutputFolderError for each refusal, chained to the cause."""
    try:
        if fleet:
            refuse_output_in_fleet(folder, fleet, given, what)
        return FolderLock(folder, holder).acquire()
    except (OutputInFleetError, FolderInUseError) as err:  # their messages say it all
        raise OutputFolderError(str(err)) from err
    except OSError as err:
        if err.errno is None:  # the lock's own refusal (a file where the folder belongs): it says it all
            raise OutputFolderError(str(err)) from err
        # the system's: cannot be made or opened (permissions, a read-only disk, a file on the way)
        where = f" ({err.filename})" if err.filename and Path(err.filename) != Path(folder) else ""
        raise OutputFolderError(f"cannot write {what} {folder}: {err.strerror}{where}; choose another folder") from err


def take_out_folder(args: argparse.Namespace, holder: str) -> FolderLock:
    """`take_output_folder` for a command's `--out`, outside the `--fleet` it reads (and its flags)."""
    return take_output_folder(args.out, holder, "--out", getattr(args, "fleet", "") or "", given_in_args(args))


def refuse_out_in_fleet(args: argparse.Namespace) -> None:
    """OutputFolderError when a command's `--out` is, or lies inside, what its `--fleet` is read from."""
    if args.out and getattr(args, "fleet", None):
        try:
            refuse_output_in_fleet(args.out, args.fleet, given_in_args(args), "--out")
        except OutputInFleetError as err:
            raise OutputFolderError(str(err)) from err
