"""drive-hil as a library: load a scenario, run it, read a typed report.

::

    from drive_hil.api import load, run_in_process, run_processes

    sc = load("pmsm_seed", overrides=["run.duration_s=0.2"])
    report = run_in_process(sc)                     # both nodes in this process, virtual bus
    assert report.passed, report.failed_criteria
    print(report.criterion("speed_final_error_rpm").value, report.to_json()[:80])

    report = run_processes("pmsm_seed", out="runs/seed")   # two processes, as `drive-hil run`

``run_in_process`` runs the emulator in the calling thread and drive-hil's controller in a
second thread, on any pair of :class:`can.BusABC` (two ``virtual`` buses on a fresh channel by
default). Given only ``emulator_bus`` it runs the emulator alone, against whatever controller
answers on that bus (the controller under test). ``run_processes`` is ``drive-hil run``: two
processes on udp_multicast (in a private network namespace) or socketcan, with the run folder
(frames log, trace, plots, report.json) in ``out``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import json
import os
import signal
import subprocess
import sys
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import numpy as np

from drive_hil import motors
from drive_hil.config import Scenario
from drive_hil.errors import HilError
from drive_hil.faults import with_fault_roles
from drive_hil.jsonout import dumps
from drive_hil.runner import interruptible
from drive_hil.scenario import load_scenario, resolve_scenario

__all__ = ["Criterion", "Report", "load", "run_in_process", "run_processes"]

_channels = itertools.count()


@dataclass(frozen=True)
class Criterion:
    """One pass/fail criterion of a report: ``value <= limit`` (``limit`` None: unbounded)."""

    name: str
    value: float | None
    limit: float | None
    passed: bool


@dataclass(frozen=True)
class Report:
    """A run's report: the typed fields most tests assert on, and the whole report.json as
    ``data`` (its keys are documented in docs/scenarios.md)."""

    data: dict[str, Any]

    @property
    def passed(self) -> bool:
        return bool(self.data.get("passed"))

    @property
    def scenario(self) -> str:
        return str(self.data.get("scenario", ""))

    @property
    def criteria(self) -> list[Criterion]:
        return [Criterion(c["name"], c["value"], c["limit"], bool(c["passed"]))
                for c in (self.data.get("criteria") or [])]

    @property
    def failed_criteria(self) -> list[Criterion]:
        return [c for c in self.criteria if not c.passed]

    @property
    def problems(self) -> list[str]:
        return list(self.data.get("problems") or [])

    @property
    def cycles(self) -> int:
        return int(self.data.get("cycles") or 0)

    def criterion(self, name: str) -> Criterion:
        for c in self.criteria:
            if c.name == name:
                return c
        raise KeyError(f"no criterion {name!r}; the report has "
                       f"{', '.join(c.name for c in self.criteria) or 'none'}")

    def __getitem__(self, key: str) -> Any:
        return self.data[key]

    def to_json(self, indent: int | None = 2) -> str:
        """Strict JSON (no NaN or infinity: those are null)."""
        return dumps(self.data, indent)

    @classmethod
    def from_json(cls, text: str) -> Report:
        data = json.loads(text)
        if not isinstance(data, dict):
            raise ValueError("a report is a JSON object")
        return cls(data)

    @classmethod
    def load(cls, path: str | Path) -> Report:
        """A report.json written by ``drive-hil run`` or ``drive-hil emulator --report``."""
        return cls.from_json(Path(path).read_text())


def load(scenario: str | Path | Scenario, overrides: Sequence[str] = ()) -> Scenario:
    """A scenario by packaged name (``"pmsm_seed"``) or file path, with ``--set``-style
    overrides (``"run.duration_s=0.5"``). Bad files or values raise
    :class:`drive_hil.errors.ConfigError` with one clear line."""
    if isinstance(scenario, Scenario):
        if not overrides:
            return scenario
        if not scenario.source:
            raise HilError("a scenario built from a dict takes no overrides: change the dict")
        return load_scenario(scenario.source, [*scenario.overrides, *overrides])
    return load_scenario(resolve_scenario(scenario), list(overrides))


def _close(bus: can.BusABC) -> None:
    bus.shutdown()


def run_in_process(scenario: str | Path | Scenario, *, overrides: Sequence[str] = (),
                   emulator_bus: can.BusABC | None = None,
                   controller_bus: can.BusABC | None = None,
                   out: str | Path | None = None) -> Report:
    """Run ``scenario`` in this process and return its report (lockstep or real time, as the
    scenario says). Buses passed in are the caller's to shut down; buses made here are shut
    down here. With ``out``, report.json and trace.npz are written there."""
    sc = load(scenario, overrides)
    alone = emulator_bus is not None and controller_bus is None
    sc = dataclasses.replace(sc, faults=with_fault_roles(sc.faults, emulator_alone=alone))
    own: list[can.BusABC] = []
    if emulator_bus is None:
        channel = f"drive-hil-api-{os.getpid()}-{next(_channels)}"
        emulator_bus = can.Bus(interface="virtual", channel=channel)
        own.append(emulator_bus)
        if controller_bus is None:
            controller_bus = can.Bus(interface="virtual", channel=channel)
            own.append(controller_bus)
    try:
        # the controller is built (its receive filters set) before the emulator's first frame
        controller = (motors.controller_node(sc, controller_bus)
                      if controller_bus is not None else None)
        emulator = motors.emulator_node(sc, emulator_bus)
        results: dict[str, Any] = {}
        errors: list[BaseException] = []

        def control() -> None:
            try:
                assert controller is not None
                results["controller"] = controller.run()
            except BaseException as exc:  # reported by the caller's thread, not lost
                errors.append(exc)

        thread = threading.Thread(target=control, name="drive-hil controller", daemon=True)
        if controller is not None:
            thread.start()
        # Ctrl-C or SIGTERM end the run as in `drive-hil run`: outputs off, the controller
        # told, a report with ended_by "interrupted" (signal handlers: main thread only)
        stoppable = (interruptible() if threading.current_thread() is threading.main_thread()
                     else contextlib.nullcontext())
        with stoppable:
            emu = emulator.run()
        if controller is not None:
            # the controller ends on FINISHED or, failing that, on its peer timeout
            thread.join(timeout=sc.run.peer_timeout_s + 30.0)
            if thread.is_alive():
                raise HilError("the in-process controller did not end after the emulator")
        if errors:
            raise errors[0]
    finally:
        for bus in own:
            _close(bus)
    ctrl = results.get("controller")
    return _report(sc, emulator_bus, emu, ctrl, out)


def _report(sc: Scenario, bus: can.BusABC, emu: Any, ctrl: Any,
            out: str | Path | None) -> Report:
    from drive_hil.report import build_report, verdict_first
    from drive_hil.runner import REPORT_JSON, exit_status, write_json

    problems = ([f"rig: interrupted by {signal.Signals(emu.interrupted_by).name}"]
                if emu.interrupted_by is not None else [])
    trace = emu.trace
    data = build_report(sc, f"{bus.__class__.__name__}:{bus.channel_info}", emu.summary(),
                        ctrl.summary() if ctrl is not None else None, trace,
                        {"emulator": os.getpid(),
                         "controller": os.getpid() if ctrl is not None else None},
                        emu.wall_time_s, problems, controller_expected=ctrl is not None)
    data["ended_by"] = emu.exit_reason
    if emu.interrupted_by is not None:
        data["passed"] = False
    data["exit_status"] = exit_status(data, emu.interrupted_by)
    data["in_process"] = True
    report = Report(json.loads(Report(verdict_first(data)).to_json(indent=None)))
    if out is not None:
        d = Path(out)
        d.mkdir(parents=True, exist_ok=True)
        write_json(d / REPORT_JSON, report.data)
        from drive_hil.references import reference_column

        np.savez(d / "trace.npz", **trace,
                 omega_ref=reference_column(sc.reference)(np.asarray(trace["t"])))
    return report


def run_processes(scenario: str | Path | Scenario, *, overrides: Sequence[str] = (),
                  out: str | Path = "runs/latest", bus: str = "auto",
                  plots: bool = False, wall_timeout_s: float | None = None) -> Report:
    """``drive-hil run``: the emulator and drive-hil's controller as two processes on ``bus``
    (a bus spec as on the command line; ``auto``: socketcan:vcan0 where it is up, else
    udp_multicast in a private network namespace). Raises :class:`drive_hil.errors.HilError`
    with the command's one-line reason when the run could not start (a bad scenario, a bus
    that cannot be opened); a run that ran and failed is a report with ``passed`` False."""
    if isinstance(scenario, Scenario):
        if not scenario.source:
            raise HilError("run_processes needs a scenario file: save the dict as TOML")
        overrides = [*scenario.overrides, *overrides]
        scenario = scenario.source
    cmd = [sys.executable, "-P", "-m", "drive_hil.cli", "run", str(resolve_scenario(scenario)),
           "--bus", bus, "--out", str(out), "--json"]
    if not plots:
        cmd.append("--no-plots")
    if wall_timeout_s is not None:
        cmd += ["--wall-timeout", repr(float(wall_timeout_s))]
    for item in overrides:
        cmd += ["--set", item]
    # run stops itself at its wall timeout; this bound only guards against a hung start
    limit = (wall_timeout_s if wall_timeout_s is not None else 600.0) + 120.0
    try:
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=limit)
    except subprocess.TimeoutExpired:
        raise HilError(f"drive-hil run did not end within {limit:g} s") from None
    if r.returncode not in (0, 1) or not r.stdout.strip():
        lines = r.stderr.strip().splitlines()
        why = lines[-1].removeprefix("drive-hil: error: ") if lines else ""
        raise HilError(why or f"drive-hil run exited {r.returncode}")
    return Report.from_json(r.stdout)
