"""``drive-hil analyze --fail-on EXPR``: thresholds on an analysis, for CI.

An expression is ``METRIC OP VALUE`` with OP one of ``> >= < <= == !=``, for example
``deadline_misses>0``, ``bus_load>0.7``, ``e2e_errors>0``, ``latency_p99_us>=500``. The
analysis *fails* when an expression holds (the threshold is crossed), or when its metric has
no value in this log (a latency in a log without commands cannot be judged either way).
"""

from __future__ import annotations

import operator
import re
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from drive_hil.errors import ConfigError, did_you_mean

_OPS: dict[str, Callable[[float, float], bool]] = {
    ">=": operator.ge, "<=": operator.le, "==": operator.eq, "!=": operator.ne,
    ">": operator.gt, "<": operator.lt,
}
_EXPR = re.compile(r"^\s*([a-z0-9_]+)\s*(>=|<=|==|!=|>|<)\s*([-+0-9.eE]+)\s*$")


def _messages_sum(res: dict[str, Any], pick: Callable[[dict[str, Any]], float | None]
                  ) -> float:
    return float(sum(pick(m) or 0 for m in res.get("messages", {}).values()))


def _e2e(m: dict[str, Any], *states: str) -> float:
    e = m.get("e2e") or {}
    return float(sum(e.get(s, 0) for s in states))


def _latency(key: str) -> Callable[[dict[str, Any]], float | None]:
    return lambda res: (res.get("latency_us") or {}).get(key)


#: metric name -> how to read it from the analysis, and what it means
METRICS: dict[str, tuple[Callable[[dict[str, Any]], float | None], str]] = {
    "frames": (lambda r: r.get("frames"), "frames in the log"),
    "deadline_misses": (lambda r: r.get("deadline_misses"),
                        "sensor-to-command latencies above the deadline"),
    "bus_load": (lambda r: (r.get("bus_load") or {}).get("exact"),
                 "bus load over the whole log, exact frame lengths (0..1)"),
    "bus_load_max_window": (lambda r: (r.get("bus_load") or {}).get("max_window"),
                            "highest bus load in a full 100 ms window"),
    "bus_load_worst_case": (lambda r: (r.get("bus_load") or {}).get("worst_case"),
                            "bus load with worst-case stuffing"),
    "e2e_errors": (lambda r: _messages_sum(r, lambda m: _e2e(
        m, "WRONGCRC", "WRONGSEQUENCE", "REPEATED")), "frames with a wrong CRC, a counter "
                   "jump beyond the tolerance or a repeated counter"),
    "e2e_lost": (lambda r: _messages_sum(r, lambda m: (m.get("e2e") or {}).get("lost", 0)),
                 "frames missing by their E2E counters"),
    "cycle_violations": (lambda r: _messages_sum(r, lambda m: m.get("cycle_violations")),
                         "intervals outside the cycle-time tolerance"),
    "gaps": (lambda r: _messages_sum(r, lambda m: m.get("gaps")),
             "intervals longer than two cycles"),
    "wrong_length": (lambda r: _messages_sum(r, lambda m: m.get("wrong_length")),
                     "frames whose length differs from the DBC's"),
    "out_of_range": (lambda r: _messages_sum(r, lambda m: sum(
        s["out_of_range"] for s in m.get("signals", {}).values())),
                     "signal values outside the DBC's minimum..maximum"),
    "unknown_frames": (lambda r: float(sum((r.get("unknown_ids") or {}).values())),
                       "frames with an ID the DBC does not define"),
    "error_frames": (lambda r: r.get("error_or_remote_frames"), "error or remote frames"),
    "latency_p50_us": (_latency("p50"), "median sensor-to-command latency [us]"),
    "latency_p99_us": (_latency("p99"), "99th percentile latency [us]"),
    "latency_max_us": (_latency("max"), "highest latency [us]"),
    "wcrt_exceeded": (lambda r: (float(len(r["wcrt"]["exceeded"])) if "wcrt" in r else None),
                      "messages whose measured response exceeds the WCRT bound (--wcrt)"),
}


@dataclass(frozen=True)
class Threshold:
    metric: str
    op: str
    value: float

    def __str__(self) -> str:
        return f"{self.metric}{self.op}{self.value:g}"


def parse_threshold(text: str) -> Threshold:
    m = _EXPR.match(text)
    if not m:
        raise ConfigError(f"--fail-on {text!r}: expected METRIC OP VALUE, for example "
                          f"deadline_misses>0")
    name, op, value = m.groups()
    if name not in METRICS:
        raise ConfigError(f"--fail-on {text!r}: unknown metric {name}; "
                          f"{did_you_mean(name, METRICS)}known: {', '.join(METRICS)}")
    try:
        number = float(value)
    except ValueError:
        raise ConfigError(f"--fail-on {text!r}: {value!r} is not a number") from None
    return Threshold(name, op, number)


def crossed(res: dict[str, Any], thresholds: list[Threshold]) -> list[str]:
    """One line per threshold crossed (or not judgeable), empty when the log passes."""
    out = []
    for th in thresholds:
        value = METRICS[th.metric][0](res)
        if value is None:
            out.append(f"{th}: {th.metric} has no value in this log")
        elif _OPS[th.op](float(value), th.value):
            out.append(f"{th}: {th.metric} is {float(value):g}")
    return out
