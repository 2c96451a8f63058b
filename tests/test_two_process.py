"""Cross-process runs over udp_multicast, each inside a private network namespace."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from drive_hil.host import netns
from drive_hil.wire.bus import DEFAULT_MULTICAST_GROUP

ROOT = Path(__file__).resolve().parent.parent

pytestmark = pytest.mark.netns
needs_netns = pytest.mark.skipif(not netns.available(), reason="no private network namespace")


def _in_netns(*cmd: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*netns.unshare_argv(), *cmd], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


@needs_netns
def test_transport_contract_on_udp_multicast_in_a_namespace() -> None:
    r = _in_netns(sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                  "tests/transport", "--bus", f"udp_multicast:{DEFAULT_MULTICAST_GROUP}")
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-2000:]
    assert " passed" in r.stdout and " failed" not in r.stdout


@needs_netns
def test_drive_hil_run_seed_scenario_in_two_processes(tmp_path: Path) -> None:
    """The README's main job: two processes, namespace made by drive-hil itself."""
    out = tmp_path / "run"
    r = subprocess.run([sys.executable, "-m", "drive_hil.cli", "run", "scenarios/pmsm_seed.toml",
                        "--out", str(out)], capture_output=True, text=True, timeout=300,
                       cwd=ROOT)
    assert r.returncode == 0, r.stdout + r.stderr
    rep = json.loads((out / "report.json").read_text())
    assert rep["passed"] is True
    assert rep["bus"].startswith("udp_multicast:") or rep["bus"].startswith("socketcan:")
    pids = rep["processes"]
    assert pids["emulator"] != pids["controller"]
    assert rep["emulator"]["pid"] == pids["emulator"]
    assert rep["controller"]["pid"] == pids["controller"]
    assert rep["cycles"] == 5000 and rep["frames"]["lost"] == 0
    assert rep["tracking"]["speed_final_error_rpm"] < 1.0
    assert rep["tracking"]["i_d_final_error_a"] < 0.05
    # the load step really happened and was ridden out: speed dipped, then recovered
    assert rep["tracking"]["speed_max_error_rpm"] > 50
    for key in ("p50", "p99", "max"):
        assert rep["latency_us"][key] > 0
    assert all(c["passed"] for c in rep["criteria"])
    # the recording holds every frame: 2 sensor frames + 1 command per cycle, plus status
    import can

    frames = list(can.LogReader(str(out / "frames.blf")))
    assert len(frames) >= 3 * rep["cycles"]
    ids = {m.arbitration_id for m in frames}
    assert {0x100, 0x200, 0x210, 0x380} <= ids
    # seed 001: all three estimates, published on the bus, end within 2 % of the truth
    assert set(rep["estimates"]) == {"R_s", "psi_m", "T_L"}
    for name, est in rep["estimates"].items():
        assert est["rel_error"] < 0.02, name
        assert est["initial"] != pytest.approx(est["true"], rel=0.1), name
        assert est["settle_time_s"] is not None, name
    assert rep["estimates"]["T_L"]["settle_time_s"] > 0.1  # it settles after the step
    for png in ("speed.png", "currents.png", "voltages.png", "estimates.png"):
        assert (out / png).stat().st_size > 10_000


@needs_netns
def test_emulator_alone_reaches_safe_state_and_exits_nonzero(tmp_path: Path) -> None:
    r = _in_netns(sys.executable, "-m", "drive_hil.cli", "emulator", "scenarios/pmsm_seed.toml",
                  "--bus", f"udp_multicast:{DEFAULT_MULTICAST_GROUP}", "--out", str(tmp_path),
                  "--set", "run.startup_timeout_s=0.5", timeout=120)
    assert r.returncode == 1, r.stderr
    emu = json.loads((tmp_path / "emulator.json").read_text())
    assert emu["safe_state"]["entered"] is True
    assert emu["exit_reason"] == "no_controller"


@needs_netns
def test_killed_controller_leads_to_safe_state_and_a_clear_failure(tmp_path: Path) -> None:
    """kill -9 of the controller mid-run, once the loop is seen running (the frame spool has
    grown by 300 kB: an event, not a wall time): after run.peer_timeout_s of silence the
    emulator latches PEER_LOST, run exits 1, and the frames and trace up to then are kept."""
    script = (
        "import os, signal, subprocess, sys, time, threading\n"
        "from pathlib import Path\n"
        "orig = subprocess.Popen\n"
        f"spool = Path({str(tmp_path)!r}) / 'frames.spool'\n"
        "def kill_when_running(p):\n"
        "    end = time.monotonic() + 120\n"
        "    while time.monotonic() < end and p.poll() is None:\n"
        "        if spool.exists() and spool.stat().st_size > 300_000:\n"
        "            os.kill(p.pid, signal.SIGKILL)\n"
        "            return\n"
        "        time.sleep(0.01)\n"
        "def popen(cmd, *a, **k):\n"
        "    p = orig(cmd, *a, **k)\n"
        "    if 'controller' in cmd:\n"
        "        threading.Thread(target=kill_when_running, args=(p,), daemon=True).start()\n"
        "    return p\n"
        "subprocess.Popen = popen\n"
        "from drive_hil.cli import main\n"
        f"sys.exit(main(['run', 'scenarios/pmsm_seed.toml', '--out', {str(tmp_path)!r},\n"
        "    '--no-plots', '--set', 'run.duration_s=30', '--set', 'run.peer_timeout_s=0.5']))\n"
    )
    r = _in_netns(sys.executable, "-c", script, timeout=200)
    assert r.returncode == 1, r.stdout + r.stderr
    assert "controller process was killed by SIGKILL" in r.stdout
    rep = json.loads((tmp_path / "report.json").read_text())
    assert rep["passed"] is False
    assert rep["safe_state"]["entered"] is True
    assert rep["safe_state"]["fault"] == "PEER_LOST", rep["safe_state"]
    assert "silent for 0.5 s" in rep["safe_state"]["reason"]
    assert 0 < rep["sim_time_s"] < 30
    with np.load(tmp_path / "trace.npz") as z:  # the records up to the end
        assert z["t"].size == rep["cycles"] > 0
    assert rep["frames"]["tx"] > 0 and (tmp_path / "frames.blf").stat().st_size > 0


@needs_netns
def test_pytest_plugin_example_runs_in_a_namespace() -> None:
    """The documented plugin example, on udp_multicast inside a private namespace (not -q:
    the header line shows)."""
    r = _in_netns(sys.executable, "-m", "pytest", "-p", "no:cacheprovider",
                  "examples/pytest_plugin", "--drive-hil-bus",
                  f"udp_multicast:{DEFAULT_MULTICAST_GROUP}")
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-2000:]
    assert "2 passed" in r.stdout
    assert "drive-hil 0.1.0: bus udp_multicast" in r.stdout  # the session's header line


@needs_netns
def test_pytest_plugin_example_runs_on_two_workers_apart() -> None:
    """pytest -n 2: each worker's emulator on its own ports, the controllers told by run.bus."""
    r = _in_netns(sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-n", "2",
                  "examples/pytest_plugin", "--drive-hil-bus",
                  f"udp_multicast:{DEFAULT_MULTICAST_GROUP}")
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-2000:]
    assert "2 passed" in r.stdout


def test_pytest_plugin_fails_at_once_in_one_line_on_a_bus_it_cannot_open() -> None:
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                        "examples/pytest_plugin", "--drive-hil-bus", "socketcan:nope0"],
                       capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert r.returncode == 1
    lines = [ln for ln in r.stdout.splitlines() if "cannot be used here" in ln]
    assert lines and all("socketcan:nope0" in ln for ln in lines), r.stdout[-3000:]
    assert "Traceback" not in r.stdout
