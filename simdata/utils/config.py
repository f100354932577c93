"""Config dataclasses: loading from a parsed YAML / JSON dict, and validation from declared bounds.

A config is a dataclass. A numeric field declares its valid interval where it is defined, with
:func:`bounded`, the way ``simdata.shapes`` declares ``PARAM_RANGES`` for shape parameters; the
dataclass's ``__post_init__`` calls :func:`check_bounds`, which checks (and converts) every such
field with :mod:`simdata.utils.checks`, so the message names the field::

    @dataclass
    class TrainConfig:
        lr: float = bounded(1e-4, lo=0.0, lo_open=True)
        epochs: int = bounded(150, lo=1, integer=True)
        grad_clip: float | None = bounded(5.0, lo=0.0, optional=True)

        def __post_init__(self):
            check_bounds(self, prefix="train.")

    TrainConfig(lr=-1)          # ValueError: train.lr must be a number > 0.0, got -1
    from_dict(TrainConfig, {"lr": 1e-3, "epoch": 3}, "config.train")
    # ValueError: config.train: unknown key(s) ['epoch']; known keys are ['epochs', 'grad_clip', 'lr']

Relations between fields (min < max, one switch requiring another) stay hand-written in
``__post_init__``, after :func:`check_bounds`. :func:`field_bounds` lists the declared bounds of a
class (for documentation and tests, as ``PARAM_RANGES`` does).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from simdata.utils.checks import check_number, check_pair

__all__ = ["Bounds", "bounded", "check_bounds", "field_bounds", "check_keys", "from_dict"]

_KEY = "simdata.utils.config.bounds"


@dataclass(frozen=True)
class Bounds:
    """Declared valid values of one config field.

    Attributes:
        lo, hi: interval bounds (``None`` = unbounded), inclusive unless ``lo_open`` / ``hi_open``.
        integer: the value (each element of a pair) must be an integer.
        pair: the value is a ``(min, max)`` pair with both elements within the bounds.
        optional: ``None`` is also accepted (and kept).
    """

    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    integer: bool = False
    pair: bool = False
    optional: bool = False

    def check(self, value: Any, name: str) -> Any:
        """The value converted (float / int / tuple), or ``ValueError`` naming ``name``."""
        if value is None and self.optional:
            return None
        if self.pair:
            return check_pair(value, name, self.lo, self.hi, integer=self.integer)
        try:
            return check_number(value, name, self.lo, self.hi, lo_open=self.lo_open,
                                hi_open=self.hi_open, integer=self.integer)
        except ValueError as e:
            if not self.optional:
                raise
            raise ValueError(str(e).replace(", got ", " or null, got ", 1)) from None


def bounded(default: Any = dataclasses.MISSING, *, lo: float | None = None, hi: float | None = None,
            lo_open: bool = False, hi_open: bool = False, integer: bool = False, pair: bool = False,
            optional: bool = False, **field_kwargs: Any) -> Any:
    """A ``dataclasses.field`` with ``default`` whose valid values are declared (see :class:`Bounds`).

    ``pair=True`` fields usually hold tuples: pass the tuple as ``default`` (immutable, allowed).
    Other ``dataclasses.field`` keywords pass through.
    """
    if lo is not None and hi is not None and lo > hi:
        raise ValueError(f"bounded: lo {lo} > hi {hi}")
    bounds = Bounds(lo, hi, lo_open, hi_open, integer, pair, optional)
    metadata = {**field_kwargs.pop("metadata", {}), _KEY: bounds}
    return dataclasses.field(default=default, metadata=metadata, **field_kwargs)


def field_bounds(cls_or_obj: Any) -> dict[str, Bounds]:
    """Field name -> :class:`Bounds` of every field declared with :func:`bounded`."""
    return {f.name: f.metadata[_KEY] for f in dataclasses.fields(cls_or_obj) if _KEY in f.metadata}


def check_bounds(obj: Any, prefix: str = "", flags: bool = False) -> None:
    """Check every :func:`bounded` field of dataclass ``obj`` and store the converted value.

    Works on frozen dataclasses too. Messages name the field as ``{prefix}{field}``, e.g.
    ``prefix="train."`` gives ``train.lr must be a number > 0.0, got -1``; with ``flags`` as the
    command-line flag of a field, ``--{field}`` with hyphens (``--log-every must be ...``).
    """
    for name, bounds in field_bounds(obj).items():
        label = "--" + name.replace("_", "-") if flags else f"{prefix}{name}"
        object.__setattr__(obj, name, bounds.check(getattr(obj, name), label))


def check_keys(cls: Any, data: Any, where: str) -> None:
    """``ValueError`` naming ``where`` unless ``data`` is a mapping whose keys are fields of ``cls``."""
    if not isinstance(data, dict):
        raise ValueError(f"{where}: expected a mapping, got {type(data).__name__}")
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {unknown}; known keys are {sorted(known)}")


def from_dict(cls: Any, data: Any, where: str) -> Any:
    """``cls(**data)`` after :func:`check_keys`, YAML lists turned into tuples.

    The dataclass's own ``__post_init__`` validates the values (with :func:`check_bounds`); its
    ``ValueError`` is re-raised prefixed with ``where`` unless it already names it.
    """
    check_keys(cls, data, where)
    try:
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})
    except ValueError as e:
        if str(e).startswith(where):
            raise
        raise ValueError(f"{where}: {e}") from None
