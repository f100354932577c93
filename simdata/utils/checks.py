"""One vocabulary for argument checks: each raises a one-line ``ValueError`` naming the argument.

>>> from simdata.utils.checks import check_number, check_pair, check_array
>>> check_number(0.5, "p_upright", 0.0, 1.0)
0.5
>>> check_number(1.5, "p_upright", 0.0, 1.0)
Traceback (most recent call last):
ValueError: p_upright must be a number in [0.0, 1.0], got 1.5
>>> check_pair([0.4, 1.5], "camera_distance_m", 0.1, 10.0)
(0.4, 1.5)
>>> check_array([[0, 0, 1]], "points", shape=(None, 3)).shape
(1, 3)

Every check returns the value it accepted, converted (``float`` / ``int`` / tuple / float64
array), so a caller writes ``self.x = check_number(self.x, "x", 0, 1)``. Messages read
``{name} must be {what}, got {value}``. Bounds are inclusive unless ``lo_open`` / ``hi_open``;
``None`` (or an infinite bound) means unbounded on that side. Numbers must be finite, and
``bool`` is never accepted as a number. Shapes are checked through ``.shape``, so torch tensors
work with :func:`check_shape` without this module importing torch.
"""
from __future__ import annotations

import math
import reprlib
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

__all__ = ["describe_interval", "check_number", "check_integer", "check_bool", "check_choice",
           "check_pair", "check_shape", "check_finite", "check_array", "machine_memory_bytes",
           "check_fits_memory", "check_workers"]

_REPR = reprlib.Repr()
_REPR.maxstring, _REPR.maxother, _REPR.maxlist, _REPR.maxtuple = 60, 60, 8, 8
_NUMBER_TYPES = (int, float, np.integer, np.floating)


def _show(value: Any) -> str:
    """A short one-line repr of ``value`` for a message (arrays by shape and dtype)."""
    if hasattr(value, "shape") and hasattr(value, "dtype") and getattr(value, "ndim", 0) > 0:
        return f"an array of shape {tuple(value.shape)} ({value.dtype})"
    return _REPR.repr(value).replace("\n", " ")


def _bound(x: float | None) -> float | None:
    return None if x is None or (isinstance(x, float) and math.isinf(x)) else x


def describe_interval(lo: float | None = None, hi: float | None = None, lo_open: bool = False,
                      hi_open: bool = False) -> str:
    """``"in [0, 1)"``, ``">= 0"``, ``"> 0"``, ``"<= 5"`` or ``""`` (unbounded) for a message."""
    lo, hi = _bound(lo), _bound(hi)
    if lo is not None and hi is not None:
        return f"in {'(' if lo_open else '['}{lo}, {hi}{')' if hi_open else ']'}"
    if lo is not None:
        return f"{'>' if lo_open else '>='} {lo}"
    if hi is not None:
        return f"{'<' if hi_open else '<='} {hi}"
    return ""


def _inside(v, lo, hi, lo_open, hi_open) -> bool:
    lo, hi = _bound(lo), _bound(hi)
    if lo is not None and (v < lo or (lo_open and v == lo)):
        return False
    return not (hi is not None and (v > hi or (hi_open and v == hi)))


#: PyYAML (YAML 1.1) reads 1e-3 without a dot as a string; say so where a number was expected.
_YAML_HINT = " (a string: YAML reads 1e-3 without a dot as a string, write 1.0e-3)"


def _is_number_text(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def check_number(value: Any, name: str, lo: float | None = None, hi: float | None = None, *,
                 lo_open: bool = False, hi_open: bool = False, integer: bool = False) -> float | int:
    """A finite number (an ``int`` if ``integer``) within the bounds; returned as float / int.

    ``integer=True`` accepts Python and NumPy integers only (not 2.0, not True).
    """
    kind = "an integer" if integer else "a number"
    what = f"{kind} {describe_interval(lo, hi, lo_open, hi_open)}".rstrip()
    types = (int, np.integer) if integer else _NUMBER_TYPES
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, types) or not math.isfinite(value) \
            or not _inside(value, lo, hi, lo_open, hi_open):
        if not integer and what == kind:
            what = "a finite number"
        hint = _YAML_HINT if isinstance(value, str) and _is_number_text(value) else ""
        raise ValueError(f"{name} must be {what}, got {_show(value)}{hint}")
    return int(value) if integer else float(value)


def check_integer(value: Any, name: str, lo: int | None = None, hi: int | None = None) -> int:
    """``check_number(value, name, lo, hi, integer=True)``."""
    return check_number(value, name, lo, hi, integer=True)


def check_bool(value: Any, name: str) -> bool:
    """``True`` or ``False`` (NumPy bools too); 0, 1 and strings such as ``"yes"`` are refused."""
    if not isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{name} must be true or false, got {_show(value)}")
    return bool(value)


def check_choice(value: Any, name: str, choices: Iterable[Any]) -> Any:
    """One of ``choices``; returned unchanged."""
    choices = tuple(choices)
    if isinstance(value, (list, dict, set)) or value not in choices:
        raise ValueError(f"{name} must be one of {list(choices)}, got {_show(value)}")
    return value


def check_pair(value: Any, name: str, lo: float | None = None, hi: float | None = None, *,
               integer: bool = False) -> tuple:
    """A ``(min, max)`` pair of finite numbers with min <= max, both within [lo, hi]; a tuple.

    Any two-element sequence is accepted (a YAML list too). With ``integer`` the elements must
    be integral (``2`` or ``2.0``) and are returned as ints.
    """
    try:
        a, b = value
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a (min, max) pair, got {_show(value)}") from None
    kind = "integers" if integer else "numbers"
    interval = describe_interval(lo, hi)
    for v in (a, b):
        ok = not isinstance(v, (bool, np.bool_)) and isinstance(v, _NUMBER_TYPES) and math.isfinite(v)
        if not ok or (integer and int(v) != v) or not _inside(v, lo, hi, False, False):
            raise ValueError(f"{name} must be a (min, max) pair of {kind} {interval}".rstrip()
                             + f", got {_show(value)}")
    if a > b:
        raise ValueError(f"{name} must have min <= max, got {_show(value)}")
    return (int(a), int(b)) if integer else (float(a), float(b))


def _shape_text(shape: Sequence[int | str | None]) -> str:
    """``(None, 3)`` -> ``"(N, 3)"``; each ``None`` gets its own letter, unlike the given ones."""
    free = iter(c for c in "NMKLPQRSTUVW" if c not in shape)
    dims = [next(free) if d is None else str(d) for d in shape]
    return "(" + ", ".join(dims) + ("," if len(dims) == 1 else "") + ")"


def check_shape(x: Any, name: str, shape: Sequence[int | str | None]) -> Any:
    """``x.shape`` matches ``shape``; returns ``x`` unchanged (arrays, tensors).

    Each entry of ``shape`` is an int (that size), ``None`` (any size) or a letter: every
    occurrence of one letter must have the same size, e.g. ``("N", "N")`` for a square matrix.
    """
    got = tuple(getattr(x, "shape", np.shape(x)))
    want = tuple(shape)
    ok = len(got) == len(want)
    sizes: dict[str, int] = {}
    for g, w in zip(got, want) if ok else ():
        if isinstance(w, str):
            ok = ok and sizes.setdefault(w, g) == g
        elif w is not None:
            ok = ok and g == w
    if not ok:
        raise ValueError(f"{name} must have shape {_shape_text(want)}, got {tuple(int(g) for g in got)}")
    return x


def _float_array(x: Any, name: str) -> np.ndarray:
    try:
        return np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be an array of numbers, got {_show(x)}") from None


def check_finite(x: Any, name: str) -> np.ndarray:
    """``x`` as a float64 array with no NaN or inf."""
    arr = _float_array(x, name)
    bad = int(np.size(arr) - np.count_nonzero(np.isfinite(arr)))
    if bad:
        raise ValueError(f"{name} must be finite, got {bad} NaN or inf value(s) in shape {arr.shape}")
    return arr


def check_array(x: Any, name: str, shape: Sequence[int | str | None] | None = None,
                finite: bool = True) -> np.ndarray:
    """``x`` as a float64 array, of ``shape`` if given (see :func:`check_shape`), finite if asked."""
    arr = _float_array(x, name)
    if shape is not None:
        check_shape(arr, name, shape)
    return check_finite(arr, name) if finite else arr


def machine_memory_bytes() -> int:
    """This machine's physical memory in bytes (the ceiling of what any one run can hold)."""
    import os

    return int(os.sysconf("SC_PHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))


def check_fits_memory(nbytes: float, name: str, share: float = 0.5) -> float:
    """Refuse, before any work, a size whose estimated memory ``nbytes`` exceeds ``share`` of
    this machine's memory (:func:`machine_memory_bytes`): a one-line ``ValueError`` starting with
    ``name`` and giving the estimate, instead of a run the kernel's OOM killer ends."""
    limit = share * machine_memory_bytes()
    if not math.isfinite(nbytes) or nbytes > limit:
        raise ValueError(f"{name} needs about {_gib(nbytes)} of memory, more than this machine can give one run "
                         f"({share:.0%} of its {_gib(machine_memory_bytes())}): choose a smaller value")
    return nbytes


def _gib(nbytes: float) -> str:
    if not math.isfinite(nbytes):
        return "an unbounded amount"
    return f"{nbytes / 2**30:,.1f} GiB" if nbytes >= 2**30 else f"{nbytes / 2**20:,.0f} MiB"


def check_workers(value: Any, name: str = "--workers") -> int:
    """A worker-process count: an integer in [1, CPU cores x 4]."""
    import os

    return check_integer(value, name, 1, 4 * (os.cpu_count() or 1))
