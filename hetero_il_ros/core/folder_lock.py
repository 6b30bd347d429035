"""One writer per output or checkpoint folder: a lock file that names its holder.

Two trainers resuming one checkpoint folder, or two `score --out` runs sharing one output folder,
would interleave their writes and leave a mix of both. `FolderLock` takes an exclusive `flock` on
`<folder>/.lock` and writes the holder's pid and command into it; a second writer is refused with
that pid. The kernel drops the lock when its holder dies (kill -9 included), so a lock left by a
dead process is taken over with no clean-up step, and the new holder's pid replaces the old one.
"""

from __future__ import annotations

import fcntl
import os
import sys
from pathlib import Path
from types import TracebackType

LOCK_NAME = ".lock"


class FolderInUseError(RuntimeError):
    """Another live process holds the folder; the message names its pid."""


class FolderLock:
    """`with FolderLock(folder, "hetero-il score"):` — or `acquire()` now, released when the process ends."""

    def __init__(self, folder: str | Path, what: str) -> None:
        self.folder, self.what = Path(folder), what
        self.path = self.folder / LOCK_NAME
        self._fd: int | None = None
        self._made = False  # acquire made the folder

    def acquire(self) -> FolderLock:
        """FolderInUseError when another live process holds the folder; NotADirectoryError when it, or the
        nearest of its parents that exists, is a file."""
        existing = next(p for p in (self.folder, *self.folder.absolute().parents) if p.exists())
        if not existing.is_dir():
            inside = "" if existing == self.folder else f"{self.folder} lies in a file: "
            raise NotADirectoryError(
                f"{inside}{existing} is a file, not a folder: choose a folder for {self.what} to write"
            )
        self._made = not self.folder.exists()
        self.folder.mkdir(parents=True, exist_ok=True)
        while True:
            try:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            except FileNotFoundError:  # a holder that had made the folder removed it on release: make it again
                self.folder.mkdir(parents=True, exist_ok=True)
                continue
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = _read(fd)
                os.close(fd)
                raise FolderInUseError(
                    f"{self.folder} is in use by another writer ({holder or 'pid unknown'}); a folder takes one "
                    f"writer at a time: wait for that process to finish, stop it, or choose another folder"
                ) from None
            try:
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:  # released and removed between our open and our lock
                same = False
            if same:
                break
            os.close(fd)
        os.ftruncate(fd, 0)
        os.write(fd, f"pid {os.getpid()}: {self.what} ({' '.join(sys.argv)[:200]})\n".encode())
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is None:
            return
        self.path.unlink(missing_ok=True)  # while still held: a newcomer then locks a fresh file, not this one
        fcntl.flock(self._fd, fcntl.LOCK_UN)
        os.close(self._fd)
        self._fd = None
        if self._made:  # a job that failed before writing leaves no empty folder behind
            try:
                self.folder.rmdir()
            except OSError:  # it holds what the job wrote
                pass

    def __enter__(self) -> FolderLock:
        return self.acquire()

    def __exit__(self, exc_type: type | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        self.release()


def _read(fd: int) -> str:
    os.lseek(fd, 0, os.SEEK_SET)
    return os.read(fd, 512).decode(errors="replace").strip()
