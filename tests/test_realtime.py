"""Real-time runs: two processes on the wall clock (udp_multicast in a private namespace)."""

from __future__ import annotations

import itertools
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from drive_hil.host import netns

from .helpers import skip_if_the_rig_overran

ROOT = Path(__file__).resolve().parent.parent
pytestmark = [pytest.mark.netns, pytest.mark.slow,
              pytest.mark.skipif(not netns.available(), reason="no private network namespace")]


def drive_hil(*args: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "drive_hil.cli", *args], capture_output=True,
                          text=True, timeout=timeout, cwd=ROOT)


def test_realtime_1khz_for_seconds_loses_no_frame(tmp_path: Path) -> None:
    r = drive_hil("run", "scenarios/pmsm_realtime.toml", "--out", str(tmp_path), "--no-plots",
                  "--set", "run.control_period_s=1e-3", "--set", "run.duration_s=4.0",
                  "--set", "controller.k_id=150", "--set", "controller.k_id0=5600",
                  "--set", "run.log_file=frames.log",
                  # a timing test: a host hiccup must not end it through the protection
                  "--set", "plant.max_current_a=65",
                  "--set", "run.watchdog_periods=40", "--set", "controller.reset_after_s=0.02")
    rep = json.loads((tmp_path / "report.json").read_text())
    skip_if_the_rig_overran(rep)
    assert rep["mode"] == "realtime" and rep["cycles"] == 4000, r.stdout + r.stderr
    assert rep["frames"]["lost"] == 0
    # on a shared 2-core host deadlines are missed in bursts when the host is busy; a broken
    # loop misses nearly all of them. The benchmark (bench/) measures the real figures.
    assert rep["miss_rate"] < 0.5
    assert not rep["safe_state"]["latched_at_end"]
    for key in ("p50", "p99", "max"):
        assert rep["tick_jitter_us"][key] is not None and rep["latency_us"][key] > 0
    assert rep["latency_histogram"]["counts"]
    # the wall clock really paced the run: 4 s of simulated time took at least 4 s
    assert rep["emulator"]["wall_time_s"] >= 4.0
    # timing checks on both sides, driven by the cycle time
    assert rep["timing"]["emulator"]["VoltageCommand"]["frames"] >= 3900
    assert rep["timing"]["controller"]["EncoderSample"]["cycle_s"] == pytest.approx(1e-3)
    # the candump-format recording analyzes to the same picture
    a = drive_hil("analyze", str(tmp_path / "frames.log"), "--cycle-us", "1000", "--json")
    res = json.loads(a.stdout)
    # every period but those the rig overran (their samples are never published)
    skipped = rep["emulator"]["overrun"]["periods"]
    assert res["messages"]["EncoderSample"]["count"] >= 4000 - skipped
    # median: the start-up handshake re-offers sample 0 every 20 ms before the clock starts
    assert res["messages"]["EncoderSample"]["cycle_time_s"]["p50"] == pytest.approx(1e-3,
                                                                                      rel=0.02)


def _run_silence(tmp_path: Path, fault: str, duration_s: float) -> tuple[Any, dict[str, Any]]:
    """The real-time scenario with one silence fault, a reset 50 ms after the safe state, a
    40-period watchdog and criteria that let the fault happen; returns (process, report)."""
    r = drive_hil("run", "scenarios/pmsm_realtime.toml", "--out", str(tmp_path), "--no-plots",
                  "--set", f"run.duration_s={duration_s}", "--set", fault,
                  "--set", "controller.reset_after_s=0.05", "--set", "plant.max_current_a=65",
                  "--set", "run.watchdog_periods=40",
                  "--set", "criteria.safe_state_allowed=true", "--set", "criteria.miss_rate=1",
                  "--set", "criteria.lost_frames=1000000")
    rep = json.loads((tmp_path / "report.json").read_text())
    skip_if_the_rig_overran(rep)
    return r, rep


def test_silence_latches_the_safe_state_and_a_reset_frame_leaves_it(tmp_path: Path) -> None:
    fault = 'faults=[{kind = "silence", target = "command", start_s = 0.6, end_s = 0.7}]'
    r, rep = _run_silence(tmp_path, fault, 1.5)
    assert rep["cycles"] == 3000, r.stdout + r.stderr
    ev = rep["events"]
    # the watchdog (40 periods of 0.5 ms) fired during the silence (when exactly depends on
    # how far the controller lags the emulator: its silence is in its own simulated time),
    # or a host stall tripped it a little earlier: a verdict that does not depend on load
    hits = [i for i, e in enumerate(ev) if e["event"] == "safe_state"
            and e["at_s"] <= 0.7 + 0.020 + 0.0015]
    assert hits, ev
    safe = ev[hits[-1]]
    assert safe["fault"] == "COMMAND_TIMEOUT"
    later = ev[hits[-1] + 1:]
    assert later and later[0]["event"] == "reset"
    # and the silence itself was caught: a trip inside it, or the safe state still held at
    # its start (the DriveRequest that resets it is not silenced: only VoltageCommand is)
    in_silence = [e for e in ev if e["event"] == "safe_state" and 0.6 < e["at_s"] <= 0.7215]
    assert in_silence or later[0]["at_s"] > 0.6, ev
    # leaving the safe state starts from zero voltage, never from the stale held command:
    # no over-current right after a reset (the stale vector tripped it within 3 ms)
    for a, b in itertools.pairwise(ev):
        if a["event"] == "reset" and b.get("fault") == "OVERCURRENT":
            assert b["at_s"] - a["at_s"] > 0.005, ev
    assert ev[-1]["event"] == "reset"
    (f,) = rep["faults"]
    assert f["injected"] == 1 and f["detected"] == 1
    # the cycles without a command are NONEWDATA in the emulator's E2E counts
    assert rep["e2e"]["VoltageCommand"]["NONEWDATA"] >= 100
    assert rep["controller"]["resets_sent"] >= 1


def _kill_script(role: str, extra: list[str], out: Path) -> str:
    """drive-hil run, its ``role`` node killed once the loop is seen running (the spool of
    frames has grown by 300 kB, about 0.6 s of a 2 kHz loop): an event, not a wall time."""
    return (
        "import os, signal, subprocess, sys, threading, time\n"
        "from pathlib import Path\n"
        "orig = subprocess.Popen\n"
        f"spool = Path({str(out)!r}) / 'frames.spool'\n"
        "def kill_when_running(p):\n"
        "    end = time.monotonic() + 120\n"
        "    while time.monotonic() < end and p.poll() is None:\n"
        "        if spool.exists() and spool.stat().st_size > 300_000:\n"
        "            os.kill(p.pid, signal.SIGKILL)\n"
        "            return\n"
        "        time.sleep(0.01)\n"
        "def popen(cmd, *a, **k):\n"
        "    p = orig(cmd, *a, **k)\n"
        f"    if {role!r} in cmd:\n"
        "        threading.Thread(target=kill_when_running, args=(p,), daemon=True).start()\n"
        "    return p\n"
        "subprocess.Popen = popen\n"
        "from drive_hil.cli import main\n"
        f"sys.exit(main(['run', 'scenarios/pmsm_realtime.toml', '--out', {str(out)!r},\n"
        f"    '--no-plots', *{extra!r}]))\n"
    )


def test_kill_controller_in_realtime_reaches_safe_state_in_watchdog_time(tmp_path: Path) -> None:
    script = _kill_script("controller", ["--set", "run.duration_s=4",
                                              "--set", "controller.reset_after_s=0.02",
                                              "--set", "plant.max_current_a=65",
                                              "--set", "run.watchdog_periods=40"],
                          tmp_path)
    r = subprocess.run([*netns.unshare_argv(), sys.executable, "-c", script],
                       capture_output=True, text=True, timeout=200, cwd=ROOT)
    rep = json.loads((tmp_path / "report.json").read_text())
    skip_if_the_rig_overran(rep)
    assert r.returncode == 1, r.stdout + r.stderr
    assert "controller process was killed by SIGKILL" in r.stdout
    # the emulator kept its clock: the whole run was simulated, the rest in the safe state
    assert rep["cycles"] == 8000 and rep["safe_state"]["latched_at_end"]
    # the last safe state is the kill's: it came within the watchdog time (40 periods =
    # 20 ms) of the last command used; the stale command held on the spinning motor may
    # reach the over-current trip first (the trip can be no higher than the wire's 65.5 A)
    final = [e for e in rep["events"] if e["event"] == "safe_state"][-1]
    assert final["fault"] in ("COMMAND_TIMEOUT", "OVERCURRENT")
    t, last = final["at_s"], final["last_command_s"]
    # (when the kill lands in simulated time depends on how fast the processes started); a
    # period whose sample the rig itself published late does not count against the
    # controller, so the watchdog waits that much longer
    rig_late = rep["emulator"]["commands"]["emulator_misses"]
    assert 0.0 < last < t <= last + (40 + 1 + rig_late) * 5e-4 + 1e-9


def test_kill_emulator_the_controller_stops_and_run_fails_clearly(tmp_path: Path) -> None:
    script = _kill_script("emulator", ["--set", "run.duration_s=4",
                                            "--set", "run.peer_timeout_s=1.0"], tmp_path)
    r = subprocess.run([*netns.unshare_argv(), sys.executable, "-c", script],
                       capture_output=True, text=True, timeout=200, cwd=ROOT)
    # the emulator is the rig: its death is the rig's failure (exit 3), not the controller's
    assert r.returncode == 3, r.stdout + r.stderr
    assert "emulator process was killed by SIGKILL" in r.stdout
    rep = json.loads((tmp_path / "report.json").read_text())
    skip_if_the_rig_overran(rep)
    assert rep["passed"] is False and rep["failed_side"] == "rig"
    ctrl = json.loads((tmp_path / "controller.json").read_text())
    assert ctrl["exit_reason"] == "peer_lost"  # stopped commanding, exited by itself


def test_sensor_silence_switches_the_controller_outputs_off(tmp_path: Path) -> None:
    fault = 'faults=[{kind = "silence", target = "sensor", start_s = 0.5, end_s = 0.6}]'
    r, rep = _run_silence(tmp_path, fault, 1.0)
    assert rep["cycles"] == 2000, r.stdout + r.stderr
    ctrl = rep["controller"]
    assert ctrl["safe_outputs_on_silence"] >= 1
    assert ctrl["e2e"]["EncoderSample"]["NONEWDATA"] >= 100  # 0.1 s at 0.5 ms
    (f,) = rep["faults"]
    assert f["injected"] == 1 and f["detected"] == 1
