"""Real-time settings of a node process: SCHED_FIFO priority, a CPU of its own, locked memory.

``run.realtime_priority``, ``run.emulator_cpu`` / ``run.controller_cpu`` and
``run.lock_memory`` (docs/timing.md). Each is applied when the node process starts; where the
host does not permit it (no root, no CAP_SYS_NICE or rtprio limit, a CPU that does not exist)
the node stops with one clear line instead of running with timing it was not asked for.
"""

from __future__ import annotations

import ctypes
import os

from drive_hil.config import Scenario
from drive_hil.errors import ConfigError

MCL_CURRENT, MCL_FUTURE = 1, 2


def check(sc: Scenario) -> None:
    """What can be checked before the nodes start: the CPUs exist for this process."""
    cpus = os.sched_getaffinity(0)
    for role in ("emulator", "controller"):
        cpu = getattr(sc.run, f"{role}_cpu")
        if cpu is not None and cpu not in cpus:
            raise ConfigError(f"run.{role}_cpu = {cpu}: no such CPU for this process; "
                              f"CPUs here: {sorted(cpus)}")


def apply(sc: Scenario, role: str) -> dict[str, object]:
    """Apply the scenario's real-time settings to this process; returns what was applied."""
    r = sc.run
    done: dict[str, object] = {}
    cpu = r.emulator_cpu if role == "emulator" else r.controller_cpu
    if cpu is not None:
        try:
            os.sched_setaffinity(0, {cpu})
        except OSError as exc:
            raise ConfigError(f"run.{role}_cpu = {cpu}: cannot pin the {role} there "
                              f"({exc.strerror}); CPUs here: "
                              f"{sorted(os.sched_getaffinity(0))}") from exc
        done["cpu"] = cpu
    if r.lock_memory:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
            err = ctypes.get_errno()
            raise ConfigError(f"run.lock_memory: mlockall is not permitted here "
                              f"({os.strerror(err)}; needs root, CAP_IPC_LOCK or a memlock "
                              "limit)")
        done["memory_locked"] = True
    if r.realtime_priority is not None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(r.realtime_priority))
        except OSError as exc:
            raise ConfigError(f"run.realtime_priority = {r.realtime_priority}: SCHED_FIFO is "
                              f"not permitted here ({exc.strerror}; needs root, "
                              "CAP_SYS_NICE or an rtprio limit)") from exc
        done["sched_fifo"] = r.realtime_priority
    return done

