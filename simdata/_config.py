"""Mapping a parsed YAML/JSON dict onto a config dataclass, the one way every config does it."""
from __future__ import annotations

import dataclasses
from typing import Any


def check_keys(cls, data: Any, where: str) -> None:
    """``ValueError`` naming ``where`` unless ``data`` is a mapping whose keys are fields of ``cls``."""
    if not isinstance(data, dict):
        raise ValueError(f"{where}: expected a mapping, got {type(data).__name__}")
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {unknown}; known keys are {sorted(known)}")


def from_dict(cls, data: Any, where: str):
    """``cls(**data)`` after :func:`check_keys`, YAML lists turned into tuples."""
    check_keys(cls, data, where)
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})
