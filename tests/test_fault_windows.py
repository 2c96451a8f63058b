"""Every fault kind's window ends in lockstep: the run's own time moves through it, and a
silence is judged by the watchdog in simulated time, never as a lost peer."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from drive_hil import api
from drive_hil.faults import PLANT_FAULTS, WIRE_FAULTS
from drive_hil.host import netns

from .helpers import skip_if_the_rig_overran

ROOT = Path(__file__).resolve().parent.parent

#: 0.05 s of the known-parameter PMSM at 10 kHz, criteria that let a fault happen
BASE = ["run.duration_s=0.05", "criteria.safe_state_allowed=true", "criteria.miss_rate=1",
        "criteria.lost_frames=1000000", "criteria.speed_final_error_rpm=inf",
        "criteria.speed_rms_error_rpm=inf"]
#: five samples (0.5 ms), shorter than the 20-period watchdog
WINDOW = "start_s = 0.02, end_s = 0.0205"
EXTRA = {"delay": ", delay_s = 0.001", "burst_loss": ", count = 3, interval_s = 0.0002",
         "parameter_drift": ", parameter = \"r_s\", value = 2.0",
         "current_sensor_gain": ", value = 1.1", "current_sensor_offset": ", value = 0.5",
         "encoder_offset": ", value = 0.01", "encoder_noise": ", value = 0.001"}


def run(fault: str, *more: str) -> api.Report:
    return api.run_in_process("pmsm_known", overrides=[*BASE, f"faults=[{{{fault}}}]", *more])


CASES = ([(k, t) for k in WIRE_FAULTS for t in ("sensor", "command")]
         + [(k, PLANT_FAULTS[k]) for k in PLANT_FAULTS])


@pytest.mark.parametrize(("kind", "target"), CASES, ids=[f"{k}-{t}" for k, t in CASES])
def test_a_short_fault_window_ends_and_the_run_goes_on(kind: str, target: str) -> None:
    rep = run(f'kind = "{kind}", target = "{target}", {WINDOW}{EXTRA.get(kind, "")}')
    assert rep["ended_by"] == "finished", rep.problems
    assert rep.cycles == 500
    (f,) = rep["faults"]
    assert f["injected"] >= 1, f


@pytest.mark.parametrize("target", ["command", "sensor"])
def test_a_long_silence_trips_the_watchdog_in_simulated_time(target: str) -> None:
    """The example of docs/scenarios.md: 50 ms of silence against a 20-period watchdog."""
    rep = run(f'kind = "silence", target = "{target}", start_s = 0.02, end_s = 0.04',
              "criteria.safe_state_allowed=false")
    safe = rep["emulator"]["safe_state"]
    assert safe["fault"] == "COMMAND_TIMEOUT", safe
    # the 20th sample without a command after the silence began, on simulated time
    assert safe["at_s"] == pytest.approx(0.02 + 19e-4, abs=1.5e-4)
    line = next(p for p in rep.problems if "safe state" in p and "fault 0" in p)
    assert "silenced the" in line and "0.02 s to 0.04 s" in line and "silent for" not in line


def test_a_silence_shorter_than_the_watchdog_holds_the_command_and_counts_its_losses() -> None:
    rep = run(f'kind = "silence", target = "command", {WINDOW}')
    assert rep["ended_by"] == "finished" and rep["emulator"]["safe_state"]["entered"] is False
    assert rep["emulator"]["commands"]["lost"] == 5  # the five samples of the window


@pytest.mark.netns
@pytest.mark.skipif(not netns.available(), reason="no private network namespace")
@pytest.mark.parametrize("scenario", ["pmsm_known", "pmsm_realtime"])
def test_the_docs_silence_example_ends_on_the_watchdog_in_two_processes(
        tmp_path: Path, scenario: str) -> None:
    """docs/scenarios.md's example, as `drive-hil run` runs it (the compiled engine where it
    is built: a lockstep silence takes the Python engine, which gives its samples up)."""
    fault = 'faults=[{kind="silence", target="command", start_s=0.2, end_s=0.25}]'
    r = subprocess.run([*netns.unshare_argv(), sys.executable, "-m", "drive_hil.cli", "run",
                        scenario, "--no-plots", "--quiet", "--out", str(tmp_path),
                        "--set", fault, "--set", "run.duration_s=0.4"],
                       capture_output=True, text=True, timeout=300, cwd=ROOT)
    rep = json.loads((tmp_path / "report.json").read_text())
    skip_if_the_rig_overran(rep)
    safe = rep["emulator"]["safe_state"]
    assert safe["fault"] == "COMMAND_TIMEOUT", (safe, r.stderr)
    # in simulated time: lockstep's 20th period of the silence; in real time the watchdog's
    # periods after the controller's silence began (it lags the emulator a little)
    assert 0.2 <= safe["at_s"] <= 0.26, safe
    line = next(p for p in rep["problems"] if "safe state" in p and "fault 0" in p)
    assert "silenced the command frames (0.2 s to 0.25 s)" in line
    assert "silent for" not in " ".join(rep["problems"])
