"""An example of the drive-hil pytest plugin in a controller's CI.

The controller under test here is drive-hil's own, started as a separate process; an ECU
team would start theirs (or power up the real ECU on can0) in its place. Run with a bus where
both can meet: ``pytest examples/pytest_plugin --drive-hil-bus socketcan:vcan0`` (or
``udp_multicast:239.74.163.2`` inside a private network namespace); under ``pytest -n 2`` each
worker gets its own ports or axis, which ``run.bus`` and ``run.axis`` tell the controller.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SCENARIO = str(ROOT / "scenarios" / "pmsm_seed.toml")


@pytest.mark.parametrize("duration", [0.3, 0.4])
def test_controller_holds_the_seed_scenario(drive_hil_emulator, tmp_path, duration) -> None:  # type: ignore[no-untyped-def]
    run = drive_hil_emulator(SCENARIO, sets=[f"run.duration_s={duration}"])
    # the controller under test listens where this worker's emulator talks
    controller = subprocess.Popen([sys.executable, "-m", "drive_hil.cli", "controller", SCENARIO,
                                   "--bus", run.bus, "--out", str(tmp_path),
                                   "--set", f"run.duration_s={duration}",
                                   "--set", f"run.axis={run.axis}"])
    try:
        report = run.wait(timeout=300)
    finally:
        controller.wait(timeout=60)
    assert report.passed, report.failed_criteria
    assert report["frames"]["lost"] == 0
    assert report["latency_us"]["p99"] is not None
