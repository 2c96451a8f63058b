"""Clocks and timing statistics. Nodes take a clock so tests can drive time themselves."""

from __future__ import annotations

import contextlib
import math
import os
import time
from collections.abc import Sequence
from typing import Protocol

import numpy as np

__all__ = ["Clock", "CycleMonitor", "Durations", "MonotonicClock", "RigPriority",
           "histogram_us", "percentiles_us"]


class Clock(Protocol):
    def now_ns(self) -> int: ...

    def wall_s(self) -> float: ...


class MonotonicClock:
    """perf_counter_ns for intervals, time.time for frame timestamps in logs."""

    def now_ns(self) -> int:
        return time.perf_counter_ns()

    def wall_s(self) -> float:
        return time.time()


class Durations:
    """Durations in ns in constant memory, for runs of any length: the count, the exact
    maximum and a histogram of bins 1 % wide from 100 ns to 100 s, from which percentiles come
    within 1 % (:func:`percentiles_us` and :func:`histogram_us` take it like a list)."""

    LO_NS = 100.0
    RATIO = 1.01
    BINS = int(math.log(1e11 / LO_NS) / math.log(RATIO)) + 2

    __slots__ = ("count", "counts", "max")

    def __init__(self) -> None:
        self.counts = [0] * self.BINS
        self.count = 0
        self.max = 0

    def add(self, ns: int) -> None:
        self.count += 1
        if ns > self.max:
            self.max = ns
        i = 0 if ns <= 100 else int(_LOG(ns * 0.01) * _INV_LOG_RATIO) + 1
        self.counts[i if i < self.BINS else self.BINS - 1] += 1

    def values_ns(self) -> np.ndarray:
        """One representative value per sample (its bin's geometric centre, the maximum for
        the top one), in order: what the percentile and histogram functions need."""
        c = np.asarray(self.counts)
        centre = self.LO_NS * self.RATIO ** (np.arange(self.BINS) - 0.5)
        centre[0] = self.LO_NS
        out = np.repeat(np.minimum(centre, self.max), c)
        if out.size:
            out[-1] = self.max
        return out


_LOG = math.log
_INV_LOG_RATIO = 1.0 / math.log(Durations.RATIO)


def _samples(samples_ns: Sequence[int] | np.ndarray | Durations) -> np.ndarray:
    if isinstance(samples_ns, Durations):
        return samples_ns.values_ns()
    return np.asarray(samples_ns, dtype=np.float64)


def percentiles_us(samples_ns: Sequence[int] | np.ndarray | Durations) -> dict[str, float | None]:
    """p50/p99/max of durations given in ns, in microseconds (None where there are none)."""
    a = _samples(samples_ns)
    if a.size == 0:
        return {"p50": None, "p99": None, "max": None, "count": 0}
    p50, p99 = np.percentile(a, [50, 99])
    return {
        "p50": round(float(p50) * 1e-3, 3),
        "p99": round(float(p99) * 1e-3, 3),
        "max": round(float(a.max()) * 1e-3, 3),
        "count": int(a.size),
    }


def histogram_us(samples_ns: Sequence[int] | np.ndarray | Durations,
                 bins: int = 40) -> dict[str, list[float]]:
    a = _samples(samples_ns) * 1e-3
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


class RigPriority:
    """The emulator's real-time loop at SCHED_FIFO ``priority`` where the host permits it
    (cyclictest's way to a guaranteed wake-up), else on the normal scheduler: the rig asks,
    and says in its report what it got (``sched``). Only the calling thread, only inside."""

    def __init__(self, priority: int | None) -> None:
        self.priority = priority
        self.sched = "other"
        self._old: tuple[int, int] | None = None

    def __enter__(self) -> RigPriority:
        if self.priority is None:
            self.sched = "other (run.rig_priority unset)"
            return self
        policy = os.sched_getscheduler(0)
        if policy == os.SCHED_FIFO:  # run.realtime_priority set it already
            self.sched = f"fifo {os.sched_getparam(0).sched_priority}"
            return self
        try:
            old = (policy, os.sched_getparam(0).sched_priority)
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.priority))
            self._old = old
            self.sched = f"fifo {self.priority}"
        except OSError as exc:
            self.sched = f"other (SCHED_FIFO not permitted here: {exc.strerror})"
        return self

    def __exit__(self, *exc: object) -> None:
        if self._old is not None:
            with contextlib.suppress(OSError):
                os.sched_setscheduler(0, self._old[0], os.sched_param(self._old[1]))
