"""Atomic file writers: a temporary file in the target's folder, then ``os.replace``.

A reader sees the old file or the new one, never a half-written one, even when the writer is
killed mid-write; ``fsync=True`` also makes the new file survive a power cut (use it for
checkpoints). A failed write leaves no temporary file behind and the old file untouched.

>>> from simdata.utils.atomic import atomic_write_json, atomic_save
>>> atomic_write_json("out/summary.json", {"success_rate": 0.9})            # doctest: +SKIP
>>> atomic_save("out/last.pt", lambda f: torch.save(state, f), fsync=True)  # doctest: +SKIP
>>> atomic_save("out/plot.png", lambda f: fig.savefig(f, format="png"))     # doctest: +SKIP

Temporary files are named ``.{name}.{random}.tmp`` beside the target (hidden, so that folder
listings and globs such as ``results_*.pkl`` skip them); :data:`TMP_SUFFIX` lets a clean-up after
a kill recognise them. This module is the project's one atomic writer: every package writes
through it (``simdata.nocs_io.atomic_write_bytes`` is a re-export of :func:`atomic_write_bytes`).
"""
from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

PathLike = str | os.PathLike

#: Suffix of the temporary files this module creates (``.{name}.{random}.tmp``).
TMP_SUFFIX = ".tmp"

__all__ = ["TMP_SUFFIX", "write_temp", "atomic_save", "atomic_savefig", "atomic_write_bytes", "atomic_write_text",
           "atomic_write_json"]


def write_temp(path: PathLike, write: Callable[[IO[bytes]], Any], fsync: bool = False) -> Path:
    """Create a hidden temporary file beside ``path``, fill it with ``write(f)``; return its path.

    For writers that commit several files together (write every temporary, then rename each):
    the caller renames the result with ``os.replace`` and removes it if it does not. The parent
    folder is created if missing; the file gets the permissions a plain ``open`` would give
    (``mkstemp``'s own are 0600). If ``write`` raises, the temporary file is removed.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=TMP_SUFFIX)
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.fchmod(fd, 0o666 & ~umask)
        with os.fdopen(fd, "wb") as f:
            write(f)
            if fsync:
                f.flush()
                os.fsync(f.fileno())
    except BaseException:
        os.unlink(tmp)
        raise
    return Path(tmp)


def atomic_save(path: PathLike, write: Callable[[IO[bytes]], Any], fsync: bool = False) -> Path:
    """Atomically create or replace ``path`` with what ``write(f)`` writes to a binary file ``f``.

    ``write`` is any serialiser that takes an open binary file: ``lambda f: torch.save(obj, f)``,
    ``lambda f: np.save(f, arr)``, ``lambda f: fig.savefig(f, format="png")``. Returns ``path``.
    """
    path = Path(path)
    tmp = write_temp(path, write, fsync)
    try:
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def atomic_savefig(path: PathLike, fig: Any, dpi: int = 100, **savefig_kwargs: Any) -> Path:
    """Atomically write a matplotlib figure to ``path`` as PNG (``fig.savefig(f, format="png", dpi=dpi,
    **savefig_kwargs)``); returns ``path``. The figure is left open."""
    return atomic_save(path, lambda f: fig.savefig(f, format="png", dpi=dpi, **savefig_kwargs))


def atomic_write_bytes(path: PathLike, data: bytes, fsync: bool = False) -> Path:
    """Atomically create or replace ``path`` with ``data``; returns ``path``."""
    data = bytes(data)
    return atomic_save(path, lambda f: f.write(data), fsync)


def atomic_write_text(path: PathLike, text: str, fsync: bool = False, encoding: str = "utf-8") -> Path:
    """Atomically create or replace ``path`` with ``text`` (encoded, no newline translation)."""
    return atomic_write_bytes(path, text.encode(encoding), fsync)


def atomic_write_json(path: PathLike, obj: Any, indent: int | None = 1, sort_keys: bool = False,
                      allow_nan: bool = True, fsync: bool = False) -> Path:
    """Atomically write ``json.dumps(obj, ...)`` plus a final newline to ``path``.

    ``allow_nan=False`` refuses NaN / inf (strict JSON) with ``ValueError`` before anything is
    written, so a bad value never replaces a good file.
    """
    text = json.dumps(obj, indent=indent, sort_keys=sort_keys, allow_nan=allow_nan)
    return atomic_write_text(path, text + "\n", fsync)
