"""Command-line conventions the scripts share: a usage mistake or bad input is one line on stderr
and exit status 2 (no usage block, no traceback), naming the argument or file.

>>> ap = OneLineParser(prog="tool")
>>> _ = ap.add_argument("--n", type=int)
>>> ap.parse_args(["--n", "x"])  # doctest: +SKIP
error: argument --n: invalid int value: 'x' (see --help)          (on stderr, exit status 2)
"""
from __future__ import annotations

import argparse
import re
import sys

__all__ = ["OneLineParser", "fail", "first_line", "image_size"]


class OneLineParser(argparse.ArgumentParser):
    """``argparse.ArgumentParser`` whose errors are one line, ``{error_prefix}error: {message}{hint}``,
    and exit status 2."""

    def __init__(self, *args, error_prefix: str = "", hint: str = " (see --help)", **kwargs):
        super().__init__(*args, **kwargs)
        self.error_prefix, self.hint = error_prefix, hint

    def error(self, message):
        self.exit(2, f"{self.error_prefix}error: {message}{self.hint}\n")


def fail(error: object, prefix: str = "") -> int:
    """Print ``{prefix}error: {error}`` on one line of stderr (each line break and the spaces
    around it folded to one space; other spacing, as in a path, kept) and return the exit status
    2, for ``return fail(e)`` in a ``main``."""
    print(f"{prefix}error: " + re.sub(r"\s*\n\s*", " ", str(error).strip()), file=sys.stderr)
    return 2


def first_line(error: BaseException) -> str:
    """The first line of an exception's message (its type's name when the message is empty), for
    the one-line errors that wrap what a library raised."""
    return (str(error).strip().splitlines() or [type(error).__name__])[0]


def image_size(text: str, lo: int = 32, hi: int = 4096) -> tuple[int, int]:
    """An ``argparse`` type: ``"WxH"`` (e.g. ``640x480``) -> (W, H), each within [lo, hi]."""
    try:
        w, h = (int(v) for v in str(text).lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be WxH, got {text!r}") from None
    if not (lo <= w <= hi and lo <= h <= hi):
        raise argparse.ArgumentTypeError(f"must be between {lo}x{lo} and {hi}x{hi}, got {text!r}")
    return w, h
