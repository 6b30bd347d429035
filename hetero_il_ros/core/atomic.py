"""Atomic file output: a reader sees the old file or the new one, never half of one."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

_UMASK = os.umask(0)
os.umask(_UMASK)


@contextmanager
def atomic_target(path: str | Path) -> Iterator[str]:
    """A temporary file beside `path` to write; renamed over `path` when the block ends, deleted if it raises.

    For writers that stream into a file over a long job (the Rerun recording of a fit), where the
    callback form of `atomic_write` does not fit: enter it with an ExitStack at the start."""
    path = Path(path)
    if path.is_dir():  # os.replace would fail only after a temporary file was made in the folder above
        raise IsADirectoryError(f"{path} is a folder, not a file: name the file to write (in it or elsewhere)")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        yield tmp
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600; outputs are meant to be shared like any file
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write(path: str | Path, write: Callable[[str], object]) -> Path:
    """Call `write(tmp_path)` on a temporary file beside `path`, then rename it over `path`."""
    with atomic_target(path) as tmp:
        write(tmp)
    return Path(path)


def atomic_write_text(path: str | Path, text: str) -> Path:
    return atomic_write(path, lambda tmp: Path(tmp).write_text(text))


def atomic_savez(path: str | Path, arrays: dict[str, np.ndarray]) -> Path:
    """np.savez into `path` atomically (through a file object: np.savez would rename a bare path)."""

    def write(tmp: str) -> None:
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)

    return atomic_write(path, write)
