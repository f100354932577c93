"""Output folders of the commands: proven writable before any work, filled all at once.

A command that fails half-way must not leave a partial result behind (a ``metrics.json`` without
its result pickles, a ``poses.json`` without its overlay). :func:`prepare_output_dir` creates the
folder and proves it writable by creating a file in it (permission bits say little to root; a
read-only mount or a path through a regular file fails the probe), so a bad ``--out`` is reported
before minutes of work; :func:`write_files` then writes a whole set of files, each atomically
(:func:`simdata.utils.atomic.atomic_write_bytes`), and removes the ones it wrote if a later one
fails.

>>> out = prepare_output_dir("out/predict", "--out")                      # doctest: +SKIP
>>> write_files(out, {"poses.json": b"{}", "overlay.png": png_bytes})       # doctest: +SKIP
"""
from __future__ import annotations

import tempfile
from collections.abc import Mapping
from pathlib import Path

from simdata.utils.atomic import PathLike, atomic_write_bytes

__all__ = ["check_output_file", "prepare_output_dir", "write_files"]


def check_output_file(path: PathLike, name: str = "--out") -> Path:
    """``path`` names a file to write later: not a folder, and its folder exists (one-line
    ``ValueError`` starting with ``name`` otherwise); checked before the work, not after it."""
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{name} {path}: is a folder; name the file to write (e.g. {path / 'out'})")
    if not path.parent.is_dir():
        raise ValueError(f"{name} {path}: its folder {path.parent} does not exist")
    return path


def prepare_output_dir(path: PathLike, name: str = "--out") -> Path:
    """Create folder ``path`` (and its parents) and check that a file can be created in it.

    ``name`` (the argument it came from) starts the one-line ``ValueError`` raised when it cannot
    be created or written to. Returns the folder as a Path.
    """
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path, prefix=".write-probe."):
            pass
    except FileExistsError:
        raise ValueError(f"{name} {path}: exists and is not a folder") from None
    except OSError as e:
        raise ValueError(f"{name} {path}: not a writable folder ({e.strerror or e})") from None
    return path


def write_files(folder: PathLike, files: Mapping[str, bytes], name: str = "--out") -> list[Path]:
    """Write ``files`` (path relative to ``folder`` -> bytes), each atomically, sub-folders created.

    If one write fails, the files this call already wrote are removed again and a one-line
    ``ValueError`` naming ``name``, the folder and the file is raised. Returns the paths written.
    """
    folder = Path(folder)
    written: list[Path] = []
    for rel, data in files.items():
        target = folder / rel
        try:
            target.parent.mkdir(parents=True, exist_ok=True)
            atomic_write_bytes(target, data)
        except OSError as e:
            for p in written:
                p.unlink(missing_ok=True)
            raise ValueError(f"{name} {folder}: cannot write {rel} ({e.strerror or e})") from None
        written.append(target)
    return written
