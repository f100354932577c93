"""One writer per output: an exclusive ``fcntl.flock`` held for a whole run.

Two runs into the same dataset split or training folder would interleave their files (scenes of
one seed beside another's, a ``meta.json`` that matches neither). :func:`exclusive_lock` takes the
lock without waiting: a second writer is refused at once with a one-line ``ValueError`` naming the
process that holds it (from ``/proc/locks``). The kernel drops the lock when its holder ends,
however it ends (SIGKILL included), so a killed run never leaves a stale lock behind. The lock is
taken on a folder (its own descriptor: no file added, so a generated dataset stays byte-exact) or
on a lock file (created if missing and kept: unlinking a lock file races with the next writer).

>>> with exclusive_lock("out/run/.lock", "--out out/run"):      # doctest: +SKIP
...     train()
"""
from __future__ import annotations

import contextlib
import fcntl
import os
from collections.abc import Iterator
from pathlib import Path

from simdata.utils.atomic import PathLike

__all__ = ["exclusive_lock", "lock_holder"]


def lock_holder(fd: int) -> str:
    """The pid of the process holding a ``flock`` on the file open as ``fd`` (``/proc/locks``),
    or ``"unknown"`` where the kernel does not say."""
    st = os.fstat(fd)
    dev = f"{os.major(st.st_dev):02x}:{os.minor(st.st_dev):02x}:{st.st_ino}"
    try:
        with open("/proc/locks") as f:
            for line in f:
                parts = line.split()
                if "FLOCK" in parts and len(parts) >= 6 and parts[5].lower() == dev:
                    return parts[4]
    except OSError:
        pass
    return "unknown"


@contextlib.contextmanager
def exclusive_lock(path: PathLike, what: str) -> Iterator[Path]:
    """Hold an exclusive lock on ``path`` (a folder, or a file created if missing) while the
    block runs.

    ``what`` (the argument the output came from, e.g. ``"--out runs/a"``) starts the one-line
    ``ValueError`` raised at once when another process holds the lock: it names that process's pid.
    """
    path = Path(path)
    fd = os.open(path, os.O_RDONLY) if path.is_dir() else os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise ValueError(f"{what}: another writer is at work there (process {lock_holder(fd)} holds the lock "
                             f"on {path}); wait for it to end, or choose another output") from None
        yield path
    finally:
        os.close(fd)  # releases the lock
