"""Strict JSON out of every command and file: NaN and infinities become null, numpy scalars
plain numbers (``json`` would write ``NaN``, which strict parsers refuse)."""

from __future__ import annotations

import json
from typing import Any

import numpy as np


def finite(x: float) -> float | None:
    return x if x == x and abs(x) != float("inf") else None


def clean(o: Any) -> Any:
    """``o`` with every non-finite float replaced by None, recursively."""
    if isinstance(o, float):
        return finite(o)
    if isinstance(o, dict):
        return {k: clean(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [clean(v) for v in o]
    return o


def json_default(o: Any) -> Any:
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return finite(float(o))
    if isinstance(o, np.ndarray):
        return clean(o.tolist())
    raise TypeError(f"not JSON serializable: {type(o).__name__}")


def dumps(data: Any, indent: int | None = 2) -> str:
    return json.dumps(clean(data), indent=indent, default=json_default, allow_nan=False)
