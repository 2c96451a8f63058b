"""pytest plugin (entry point ``pytest11: drive_hil``): the emulator as a test fixture.

For a controller's own CI: start drive-hil's emulator for a scenario on a bus, run the
controller under test against it, assert on the emulator's report::

    def test_my_ecu_holds_speed(drive_hil_emulator):
        run = drive_hil_emulator("scenarios/pmsm_seed.toml", bus="socketcan:vcan0",
                                 sets=["criteria.estimate_rel_error=inf"])
        start_my_controller("vcan0")          # the controller under test, any language
        report = run.wait(timeout=120)
        assert report["passed"], report["criteria"]
        assert report["latency_us"]["p99"] < 500

Options: ``--drive-hil-bus SPEC`` sets the default bus (default ``socketcan:vcan0``).
Every emulator a test started is stopped at the end of the test, whatever happened.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest


def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("drive-hil")
    group.addoption("--drive-hil-bus", default="socketcan:vcan0",
                    help="bus spec for the drive_hil_emulator fixture (default socketcan:vcan0)")


class EmulatorRun:
    """A running ``drive-hil emulator`` process and, once it ends, its report."""

    def __init__(self, scenario: str, bus: str, sets: list[str], out: Path) -> None:
        self.out = out
        cmd = [sys.executable, "-m", "drive_hil.cli", "emulator", scenario, "--bus", bus, "--out",
               str(out), "--report"]
        for s in sets:
            cmd += ["--set", s]
        self.process = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                        text=True)
        self.returncode: int | None = None
        self.stderr = ""

    def wait(self, timeout: float = 300.0) -> dict[str, Any]:
        """Wait for the run to end (bounded) and return report.json."""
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
        report: dict[str, Any] = json.loads(path.read_text())
        return report

    def stop(self) -> None:
        if self.process.poll() is None:
            self.process.kill()
            self.process.communicate(timeout=30)


@pytest.fixture
def drive_hil_emulator(request: pytest.FixtureRequest) -> Iterator[Any]:
    """Factory: ``drive_hil_emulator(scenario, bus=None, sets=(), out=None) -> EmulatorRun``."""
    runs: list[EmulatorRun] = []
    default_bus = str(request.config.getoption("--drive-hil-bus"))
    tmp = tempfile.TemporaryDirectory(prefix="drive-hil-")

    def start(scenario: str, bus: str | None = None, sets: list[str] | tuple[str, ...] = (),
              out: str | Path | None = None) -> EmulatorRun:
        d = Path(out) if out is not None else Path(tmp.name) / f"run{len(runs)}"
        run = EmulatorRun(str(scenario), bus or default_bus, list(sets), d)
        runs.append(run)
        return run

    try:
        yield start
    finally:
        for r in runs:
            r.stop()
        tmp.cleanup()
