"""pytest plugin (entry point ``pytest11: drive_hil``): the emulator as a test fixture.

For a controller's own CI. Two fixtures:

``drive_hil_emulator``: drive-hil's emulator as a process on a bus, against the controller
under test (any language, any process)::

    def test_my_ecu_holds_speed(drive_hil_emulator):
        run = drive_hil_emulator("pmsm_seed", bus="socketcan:vcan0",
                                 sets=["criteria.estimate_rel_error=inf"])
        start_my_controller("vcan0", axis=run.axis)   # the controller under test
        report = run.wait(timeout=120)
        assert report["passed"], report["criteria"]
        assert report["latency_us"]["p99"] < 500

``drive_hil_in_process``: a scenario run inside the test's process
(:func:`drive_hil.api.run_in_process`), drive-hil's controller or the caller's own on a
``can.BusABC``; it returns a :class:`drive_hil.api.Report`::

    def test_the_seed_converges(drive_hil_in_process):
        report = drive_hil_in_process("pmsm_seed", sets=["run.duration_s=1"])
        assert report.criterion("speed_final_error_rpm").passed

Scenarios are packaged names (``pmsm_seed``, ``drive-hil scenarios`` lists them) or paths.
Every run's files (report.json, the frames log, trace.npz) stay under the test's
``tmp_path`` (pytest keeps the last three sessions' folders), passed or failed. Every
emulator a test started is stopped at the end of the test, whatever happened.

Parallel workers (pytest-xdist) are kept apart: worker n gets node id (axis) ``n % 8`` on a
socketcan bus and UDP ports ``43113 + 16 n`` on udp_multicast; ``run.axis`` and ``run.bus``
tell the controller under test where to listen. The default bus is ``auto``, as the CLI's
(``socketcan:vcan0`` where it is up, else udp_multicast, which needs a private network
namespace); ``--drive-hil-bus SPEC`` or the ini option ``drive_hil_bus`` sets it, and
``drive_hil_scenarios`` names a folder of the project's own scenario files (found by name).
A bus that cannot be opened fails the test at once, in one line, before the controller under
test starts. Both fixtures return a :class:`drive_hil.api.Report`. The session's header
says drive-hil's version, the bus and the engine.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import pytest

#: UDP ports one worker's runs may use (a base port plus one per axis)
PORTS_PER_WORKER = 16
BASE_PORT = 43113


def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("drive-hil")
    group.addoption("--drive-hil-bus", default=None,
                    help="bus spec for the drive_hil_emulator fixture (default: the ini option "
                         "drive_hil_bus, else auto)")
    parser.addini("drive_hil_bus", "bus spec for the drive_hil_emulator fixture (default auto)",
                  default="auto")
    parser.addini("drive_hil_scenarios", "a folder of scenario files the fixtures find by name",
                  default="")


def _bus_option(config: pytest.Config) -> str:
    return str(config.getoption("--drive-hil-bus") or config.getini("drive_hil_bus") or "auto")


def pytest_report_header(config: pytest.Config) -> str:
    from drive_hil import __version__
    from drive_hil.emulator.engine import compiled_status
    from drive_hil.engine_choice import requested

    built, why = compiled_status()
    try:
        want = requested()
    except Exception as exc:  # a wrong DRIVE_HIL_ENGINE: the header says so
        want = str(exc)
    engine = "compiled" if built and want != "python" else "python"
    return (f"drive-hil {__version__}: bus {_bus_option(config)}, engine {engine}"
            + ("" if built else f" ({why})") + f" (DRIVE_HIL_ENGINE {want})")


def _scenario(config: pytest.Config, scenario: str | Path) -> str:
    """A scenario by name from the ini option's folder, else as given (a packaged name or a
    path)."""
    folder = str(config.getini("drive_hil_scenarios") or "")
    if folder and not str(scenario).endswith(".toml"):
        candidate = Path(config.rootpath, folder, f"{scenario}.toml")
        if candidate.exists():
            return str(candidate)
    return str(scenario)


def _check_bus(spec: str) -> str:
    """The bus resolved (``auto``) and opened once: one line and a failed test where it
    cannot be, before the controller under test starts."""
    from drive_hil.errors import HilError
    from drive_hil.wire.bus import open_link, parse_spec

    try:
        resolved = str(parse_spec(spec))
        open_link(resolved).close()
    except (HilError, OSError) as exc:
        pytest.fail(f"drive-hil: the bus {spec} cannot be used here: {exc}", pytrace=False)
    return resolved


def worker_index() -> int:
    """pytest-xdist's worker number (``gw3`` -> 3); 0 without xdist."""
    m = re.fullmatch(r"gw(\d+)", os.environ.get("PYTEST_XDIST_WORKER", ""))
    return int(m.group(1)) if m else 0


def isolate(bus: str, sets: Sequence[str], worker: int) -> tuple[str, list[str], int]:
    """The bus spec and overrides that keep ``worker``'s runs apart from the other workers':
    its own UDP ports on udp_multicast, its own axis on any other bus (unless the test set
    one). Returns (bus, sets, axis)."""
    sets = list(sets)
    axis_set = [s for s in sets if s.replace(" ", "").startswith("run.axis=")]
    axis = int(axis_set[-1].split("=", 1)[1]) if axis_set else 0
    if bus.startswith("udp_multicast"):
        if "port=" not in bus:
            bus = f"{bus},port={BASE_PORT + PORTS_PER_WORKER * worker}"
    elif not axis_set and worker:
        axis = worker % 8
        sets.append(f"run.axis={axis}")
    return bus, sets, axis


class EmulatorRun:
    """A running ``drive-hil emulator`` process and, once it ends, its report."""

    def __init__(self, scenario: str, bus: str, sets: list[str], out: Path, axis: int) -> None:
        self.out = out
        self.bus = bus
        self.axis = axis
        cmd = [sys.executable, "-P", "-m", "drive_hil.cli", "emulator", scenario, "--bus", bus,
               "--out", str(out), "--report"]
        for s in sets:
            cmd += ["--set", s]
        self.process = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                        text=True)
        self.returncode: int | None = None
        self.stderr = ""

    def wait(self, timeout: float = 300.0) -> Any:
        """Wait for the run to end (bounded) and return its :class:`drive_hil.api.Report`."""
        try:
            _, self.stderr = self.process.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.stop()
            raise
        self.returncode = self.process.returncode
        path = self.out / "report.json"
        if not path.exists():
            raise RuntimeError(f"the emulator wrote no report (exit {self.returncode}): "
                               f"{self.stderr.strip()}")
        from drive_hil.api import Report

        return Report(json.loads(path.read_text()))

    def stop(self) -> None:
        if self.process.poll() is None:
            self.process.kill()
            self.process.communicate(timeout=30)


@pytest.fixture
def drive_hil_emulator(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[Any]:
    """Factory: ``drive_hil_emulator(scenario, bus=None, sets=(), out=None) -> EmulatorRun``."""
    runs: list[EmulatorRun] = []
    default_bus = _bus_option(request.config)

    def start(scenario: str, bus: str | None = None, sets: Sequence[str] = (),
              out: str | Path | None = None) -> EmulatorRun:
        d = Path(out) if out is not None else tmp_path / f"drive-hil-run{len(runs)}"
        spec, sets2, axis = isolate(_check_bus(bus or default_bus), sets, worker_index())
        run = EmulatorRun(_scenario(request.config, scenario), spec, sets2, d, axis)
        runs.append(run)
        return run

    try:
        yield start
    finally:
        for r in runs:
            r.stop()


@pytest.fixture
def drive_hil_in_process(request: pytest.FixtureRequest, tmp_path: Path) -> Callable[..., Any]:
    """Factory: ``drive_hil_in_process(scenario, sets=(), emulator_bus=None,
    controller_bus=None) -> drive_hil.api.Report``; the run's report.json and trace.npz go
    to ``tmp_path/drive-hil-inproc<n>``."""
    from drive_hil.api import run_in_process

    count = [0]

    def run(scenario: str, sets: Sequence[str] = (), emulator_bus: Any = None,
            controller_bus: Any = None) -> Any:
        out = tmp_path / f"drive-hil-inproc{count[0]}"
        count[0] += 1
        return run_in_process(_scenario(request.config, scenario), overrides=sets,
                              emulator_bus=emulator_bus,
                              controller_bus=controller_bus, out=out)

    return run
