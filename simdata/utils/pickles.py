"""Safe pickle loading: NumPy arrays, scalars and dtypes in builtin containers, nothing else.

Pickles are other people's data. A plain ``pickle.load`` runs whatever callable a file names (a
``__reduce__`` returning ``(os.system, ("...",))``). The files this project reads (SPD label files,
model-point and ``mug_meta`` pickles, NOCS / SPD / DualPoseNet result pickles, Mask R-CNN detection
pickles) hold only dicts, lists, tuples, strings, numbers and NumPy arrays, so :func:`load`
resolves only the globals those need (:data:`ALLOWED_GLOBALS`) and refuses any other one *before*
anything is called, with :class:`UnsafePickleError` (a ``ValueError``) naming the file and the
global:

* NumPy: ``numpy.ndarray``, ``numpy.dtype``, ``_reconstruct`` and ``scalar`` of
  ``numpy.core.multiarray`` (the NumPy 1.x names every SPD-era pickle carries, and the ones our
  writers emit: ``simdata.nocs_io.dumps_pickle``) and of ``numpy._core.multiarray`` (NumPy 2),
  ``_frombuffer`` of ``numpy.core.numeric`` / ``numpy._core.numeric`` (protocol 5 arrays), and
  NumPy 2's dtype classes (``numpy.dtypes.Float64DType`` ...);
* builtins: ``set``, ``frozenset``, ``bytearray``, ``complex``, ``slice``, ``range`` (also under
  Python 2's ``__builtin__``), ``collections.OrderedDict``, and ``_codecs.encode`` (how pickle
  protocols 0-2 spell a ``bytes`` object, e.g. an array's raw data).

``numpy.core`` names resolve to ``numpy._core`` under NumPy 2 (no deprecation warning). NumPy is
imported only when a pickle names it, so this module stays dependency-free (:mod:`simdata.utils`).

>>> from simdata.utils import pickles
>>> label = pickles.load("CAMERA/val/00000/0000_label.pkl")   # doctest: +SKIP
>>> pickles.loads(pickle.dumps({"a": [1, 2.0]}))
{'a': [1, 2.0]}
"""
from __future__ import annotations

import importlib
import io
import os
import pickle
from pathlib import Path
from typing import Any

__all__ = ["ALLOWED_GLOBALS", "RestrictedUnpickler", "UnsafePickleError", "load", "loads"]

#: (module, name) pairs a pickle may name: what NumPy 1.x and 2.x arrays, scalars and dtypes
#: reduce to, under both the 1.x (``numpy.core``) and the 2.x (``numpy._core``) module names,
#: plus the builtin containers and scalars that need a global.
ALLOWED_GLOBALS: frozenset[tuple[str, str]] = frozenset(
    [(f"{core}.multiarray", name) for core in ("numpy.core", "numpy._core")
     for name in ("_reconstruct", "scalar")]
    + [(f"{core}.numeric", "_frombuffer") for core in ("numpy.core", "numpy._core")]
    + [("numpy", "ndarray"), ("numpy", "dtype")]
    + [(mod, name) for mod in ("builtins", "__builtin__")
       for name in ("set", "frozenset", "complex", "slice", "range", "bytearray")]
    + [("__builtin__", "xrange"), ("collections", "OrderedDict"), ("_codecs", "encode")]
)

#: What a refusal says a pickle may hold.
ALLOWED_TEXT = "NumPy arrays, scalars and dtypes in builtin containers"


class UnsafePickleError(ValueError, pickle.UnpicklingError):
    """A pickle named a global outside :data:`ALLOWED_GLOBALS` (loading it could run code).

    Both a ``ValueError`` (what every reader of this project raises for bad input) and a
    ``pickle.UnpicklingError`` (what code written against ``pickle.load`` catches)."""


def _allowed(module: str, name: str) -> bool:
    if (module, name) in ALLOWED_GLOBALS:
        return True
    # NumPy 2's dtype classes (numpy.dtypes.Float64DType, also reachable as numpy.Float64DType).
    return module in ("numpy", "numpy.dtypes") and name.endswith("DType") and name.isidentifier()


def _resolve(module: str, name: str):
    if module == "__builtin__":  # Python 2 names (protocols 0-2 write them for Python 2 readers)
        module, name = "builtins", {"xrange": "range"}.get(name, name)
    if module.startswith("numpy.core."):
        try:
            return getattr(importlib.import_module("numpy._core" + module[len("numpy.core"):]), name)
        except ImportError:  # NumPy 1.x has only numpy.core
            pass
    obj = getattr(importlib.import_module(module), name)
    if module in ("numpy", "numpy.dtypes") and name.endswith("DType"):
        import numpy as np
        if not (isinstance(obj, type) and issubclass(obj, np.dtype)):
            raise UnsafePickleError(f"{module}.{name} is not a NumPy dtype class")
    return obj


class RestrictedUnpickler(pickle.Unpickler):
    """``pickle.Unpickler`` that resolves only :data:`ALLOWED_GLOBALS` and no persistent ids.

    ``source`` names the file in errors; other keyword arguments go to ``pickle.Unpickler``
    (``encoding="latin1"`` reads Python 2 pickles of NumPy arrays).
    """

    def __init__(self, file, source: str = "pickle", **kwargs):
        super().__init__(file, **kwargs)
        self.source = source

    def find_class(self, module: str, name: str):
        if not _allowed(module, name):
            raise UnsafePickleError(
                f"{self.source}: refused: the pickle asks for {module}.{name}, which could run code; "
                f"only {ALLOWED_TEXT} are allowed")
        try:
            return _resolve(module, name)
        except UnsafePickleError as e:
            raise UnsafePickleError(f"{self.source}: refused: {e}") from None

    def persistent_load(self, pid):
        raise UnsafePickleError(f"{self.source}: refused: the pickle uses persistent ids; only "
                                f"{ALLOWED_TEXT} are allowed")


def loads(data: bytes, where: str = "pickle", **kwargs) -> Any:
    """Unpickle ``data`` with :class:`RestrictedUnpickler`.

    Raises :class:`UnsafePickleError` naming ``where`` and the global for a pickle that names
    anything outside :data:`ALLOWED_GLOBALS`, and ``ValueError`` naming ``where`` when the data is
    empty, truncated or not a pickle.
    """
    try:
        return RestrictedUnpickler(io.BytesIO(data), where, **kwargs).load()
    except UnsafePickleError:
        raise
    except Exception as e:  # noqa: BLE001 - unpickling raises many types on corrupt input
        reason = "empty or truncated" if isinstance(e, EOFError) else f"{type(e).__name__}: {e}"
        raise ValueError(f"{where}: corrupt pickle ({reason})") from None


def load(path: str | os.PathLike, **kwargs) -> Any:
    """Read the pickle file ``path`` with :func:`loads`; ``ValueError`` naming the file when it
    is missing, unreadable, corrupt or refused."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: file not found")
    try:
        data = path.read_bytes()
    except OSError as e:
        raise ValueError(f"{path}: cannot read ({e.strerror or e})") from None
    return loads(data, str(path), **kwargs)
