"""An example of the drive-hil pytest plugin in a controller's CI.

The controller under test here is drive-hil's own, started as a separate process; an ECU
team would start theirs (or power up the real ECU on can0) in its place. Run with a bus where
both can meet: ``pytest examples/pytest_plugin --drive-hil-bus socketcan:vcan0``.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
SCENARIO = str(ROOT / "scenarios" / "pmsm_seed.toml")


def test_controller_holds_the_seed_scenario(drive_hil_emulator, request, tmp_path) -> None:  # type: ignore[no-untyped-def]
    bus = request.config.getoption("--drive-hil-bus")
    run = drive_hil_emulator(SCENARIO, bus=bus, sets=["run.duration_s=0.3"])
    controller = subprocess.Popen([sys.executable, "-m", "drive_hil.cli", "controller", SCENARIO,
                                   "--bus", bus, "--out", str(tmp_path),
                                   "--set", "run.duration_s=0.3"])
    try:
        report = run.wait(timeout=300)
    finally:
        controller.wait(timeout=60)
    assert report["passed"], report["criteria"]
    assert report["frames"]["lost"] == 0
    assert report["latency_us"]["p99"] is not None
