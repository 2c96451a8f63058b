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


#: real time: every case above, one after another in one run at 2 kHz, each for 2 ms
RT_WINDOW_S, RT_GAP_S, RT_FIRST_S, RT_PERIOD_S = 0.002, 0.01, 0.05, 5e-4
RT_EXTRA = {**EXTRA, "delay": ", delay_s = 0.0007", "burst_loss": ", count = 2, interval_s = 0.001"}


@pytest.mark.netns
@pytest.mark.slow
@pytest.mark.skipif(not netns.available(), reason="no private network namespace")
def test_every_fault_window_ends_in_real_time(tmp_path: Path) -> None:
    """Each fault kind, on each side, for four periods of the wall clock: it fires, stops at
    its window's end (no more injections than its frames or periods there), and the run goes
    on to its end without a safe state (a 40-period watchdog rides through every window)."""
    faults = []
    for i, (kind, target) in enumerate(CASES):
        start = RT_FIRST_S + i * RT_GAP_S
        faults.append(f'{{kind = "{kind}", target = "{target}", start_s = {start:.4f}, '
                      f'end_s = {start + RT_WINDOW_S:.4f}{RT_EXTRA.get(kind, "")}}}')
    duration = RT_FIRST_S + len(CASES) * RT_GAP_S
    r = subprocess.run([*netns.unshare_argv(), sys.executable, "-m", "drive_hil.cli", "run",
                        "pmsm_realtime", "--no-plots", "--quiet", "--out", str(tmp_path),
                        "--set", f"faults=[{', '.join(faults)}]",
                        "--set", f"run.duration_s={duration:.4f}",
                        "--set", "run.watchdog_periods=40", "--set", "plant.max_current_a=65",
                        *(f"--set={s}" for s in BASE[1:])],
                       capture_output=True, text=True, timeout=300, cwd=ROOT)
    rep = json.loads((tmp_path / "report.json").read_text())
    skip_if_the_rig_overran(rep)
    assert rep["ended_by"] == "finished", (rep["problems"], r.stderr)
    assert rep["emulator"]["safe_state"]["entered"] is False, rep["emulator"]["safe_state"]
    periods = round(RT_WINDOW_S / RT_PERIOD_S) + 2  # the window, and a period either side
    for f in rep["faults"]:
        assert f["injected"] >= 1, f
        per_period = 2 if f["target"] == "sensor" else 1  # classic: two sensor frames
        assert f["injected"] <= per_period * periods, f
