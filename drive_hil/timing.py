"""Clocks and timing statistics. Nodes take a clock so tests can drive time themselves."""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Protocol

import numpy as np

__all__ = ["Clock", "CycleMonitor", "MonotonicClock", "histogram_us", "percentiles_us"]


class Clock(Protocol):
    def now_ns(self) -> int: ...

    def wall_s(self) -> float: ...


class MonotonicClock:
    """perf_counter_ns for intervals, time.time for frame timestamps in logs."""

    def now_ns(self) -> int:
        return time.perf_counter_ns()

    def wall_s(self) -> float:
        return time.time()


def percentiles_us(samples_ns: Sequence[int] | np.ndarray) -> dict[str, float | None]:
    """p50/p99/max of durations given in ns, in microseconds (None where there are none)."""
    a = np.asarray(samples_ns, dtype=np.float64)
    if a.size == 0:
        return {"p50": None, "p99": None, "max": None, "count": 0}
    p50, p99 = np.percentile(a, [50, 99])
    return {
        "p50": round(float(p50) * 1e-3, 3),
        "p99": round(float(p99) * 1e-3, 3),
        "max": round(float(a.max()) * 1e-3, 3),
        "count": int(a.size),
    }


def histogram_us(samples_ns: Sequence[int] | np.ndarray, bins: int = 40) -> dict[str, list[float]]:
    a = np.asarray(samples_ns, dtype=np.float64) * 1e-3
    if a.size == 0:
        return {"edges_us": [], "counts": []}
    hi = float(np.percentile(a, 99.9)) or 1.0
    counts, edges = np.histogram(np.clip(a, 0, hi), bins=bins, range=(0.0, hi))
    return {"edges_us": [round(float(e), 3) for e in edges], "counts": [int(c) for c in counts]}


class CycleMonitor:
    """CANoe-style cycle-time check of one periodic message at its receiver.

    Each interval between two frames is checked against the relative bound
    (1 +- rel_tolerance) x cycle and, where given, absolute bounds; an interval longer than
    ``timeout_cycles`` cycles is a timeout. ``no_new_data`` counts the cycles that passed
    without a frame (AUTOSAR's NONEWDATA, one per missed cycle).
    """

    __slots__ = ("abs_max", "abs_min", "count", "cycle", "early", "hi", "last", "late", "lo",
                 "no_new_data", "timeout", "timeouts")

    def __init__(self, cycle_s: float, rel_tolerance: float = 0.5, abs_min_s: float | None = None,
                 abs_max_s: float | None = None, timeout_cycles: int = 3) -> None:
        self.cycle = cycle_s
        self.lo = (1.0 - rel_tolerance) * cycle_s
        self.hi = (1.0 + rel_tolerance) * cycle_s
        self.abs_min = abs_min_s
        self.abs_max = abs_max_s
        self.timeout = timeout_cycles * cycle_s
        self.last: float | None = None
        self.count = self.early = self.late = self.timeouts = self.no_new_data = 0

    def frame(self, t_s: float) -> None:
        last = self.last
        self.last = t_s
        self.count += 1
        if last is None:
            return
        iv = t_s - last
        if iv < self.lo or (self.abs_min is not None and iv < self.abs_min):
            self.early += 1
        elif iv > self.hi or (self.abs_max is not None and iv > self.abs_max):
            self.late += 1
            self.no_new_data += max(0, round(iv / self.cycle) - 1)
            if iv > self.timeout:
                self.timeouts += 1

    def silent_for(self, t_s: float) -> float:
        return 0.0 if self.last is None else t_s - self.last

    def summary(self) -> dict[str, int | float]:
        return {"cycle_s": self.cycle, "frames": self.count, "violations": self.early + self.late,
                "early": self.early, "late": self.late, "timeouts": self.timeouts,
                "no_new_data": self.no_new_data}
