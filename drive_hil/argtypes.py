"""argparse types for the command lines: a bad number is one line and exit 2 (argparse's own
usage error), never a traceback later."""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable


def _number(text: str, convert: Callable[[str], float], ok: Callable[[float], bool],
            wanted: str) -> float:
    try:
        value = convert(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not {wanted}") from None
    if not ok(value):
        raise argparse.ArgumentTypeError(f"must be {wanted}, got {text}")
    return value


def positive_float(text: str) -> float:
    """A finite number above zero (a bitrate, a timeout)."""
    return _number(text, float, lambda v: math.isfinite(v) and v > 0,
                   "a finite number above 0")


def nonneg_float(text: str) -> float:
    """A finite number at or above zero (a jitter)."""
    return _number(text, float, lambda v: math.isfinite(v) and v >= 0,
                   "a finite number of 0 or more")


def positive_int(text: str) -> int:
    return int(_number(text, int, lambda v: v >= 1, "a whole number of at least 1"))
