"""Start-up: either node may come up first, with any gap; a node that gives up says why in
one line; a node process holds only its own code."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from drive_hil.host import netns

ROOT = Path(__file__).resolve().parent.parent
pytestmark = [pytest.mark.netns,
              pytest.mark.skipif(not netns.available(), reason="no private network namespace")]


def inside(case: str, out: Path, *args: str) -> dict:  # type: ignore[type-arg]
    r = subprocess.run([*netns.unshare_argv(), sys.executable, "-m", "tests.netns_runs", case,
                        str(out), *args], capture_output=True, text=True, timeout=400,
                       cwd=ROOT)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return json.loads(r.stdout.strip().splitlines()[-1])  # type: ignore[no-any-return]


@pytest.mark.parametrize("first", ["controller", "emulator"])
def test_either_node_may_start_first_five_seconds_apart(tmp_path: Path, first: str) -> None:
    res = inside("startup_order", tmp_path, first, "5")
    assert res["exit"] == {"controller": 0, "emulator": 0}, res
    rep = json.loads((tmp_path / "emulator" / "report.json").read_text())
    assert rep["passed"] is True and rep["cycles"] == 2000


def test_a_controller_that_hears_no_emulator_says_so_in_one_line(tmp_path: Path) -> None:
    r = subprocess.run([*netns.unshare_argv(), sys.executable, "-m", "drive_hil.cli",
                        "controller", "pmsm_seed", "--bus", "udp_multicast:239.74.163.2",
                        "--out", str(tmp_path), "--set", "run.startup_timeout_s=0.5"],
                       capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 1
    (line,) = r.stderr.strip().splitlines()
    assert line.startswith("drive-hil controller: stopped: no emulator heard within 0.5 s")
    assert json.loads((tmp_path / "controller.json").read_text())["exit_reason"] == "no_emulator"


def test_node_processes_hold_neither_the_other_node_nor_the_orchestrations_libraries(
        tmp_path: Path) -> None:
    r = subprocess.run([sys.executable, "-m", "drive_hil.cli", "run", "pmsm_seed", "--out",
                        str(tmp_path), "--no-plots", "--quiet", "--set", "run.duration_s=0.05"],
                       capture_output=True, text=True, timeout=300, cwd=ROOT)
    rep = json.loads((tmp_path / "report.json").read_text())
    assert rep["cycles"] == 500, r.stdout + r.stderr
    assert rep["emulator"]["foreign_modules"] == []  # no controller code, asammdf, dask, ...
    assert rep["controller"]["foreign_modules"] == []  # no emulator code, asammdf, dask, ...


def _slow_controller(tmp_path: Path, seconds: float) -> dict[str, str]:
    """An environment whose controller processes sleep ``seconds`` before they start (a
    sitecustomize: in the controller process only)."""
    slow = tmp_path / "slow"
    slow.mkdir()
    (slow / "sitecustomize.py").write_text(
        "import time\n"
        "with open('/proc/self/cmdline', 'rb') as f:\n"
        "    argv = f.read().split(b'\\0')\n"
        "if b'drive_hil.cli' in argv and b'controller' in argv:\n"
        f"    time.sleep({seconds})\n")
    return {**os.environ, "PYTHONPATH": f"{slow}{os.pathsep}{ROOT}"}


def test_a_node_slower_to_start_than_the_startup_timeout_is_no_missing_peer(
        tmp_path: Path) -> None:
    """`drive-hil run` opens a start gate when both nodes are ready (imports done, bus open),
    so run.startup_timeout_s counts the handshake only: a controller process that a loaded
    host (or a VM) takes longer to start than the timeout is not a missing controller.
    Made slow here by a sitecustomize that sleeps in the controller process only."""
    env = _slow_controller(tmp_path, 4.0)
    out = tmp_path / "run"
    r = subprocess.run([*netns.unshare_argv(), sys.executable, "-m", "drive_hil.cli", "run",
                        "pmsm_known", "--bus", "udp_multicast:239.74.163.2", "--out", str(out),
                        "--no-plots", "--quiet", "--set", "run.startup_timeout_s=2"],
                       capture_output=True, text=True, timeout=300, cwd=ROOT, env=env)
    rep = json.loads((out / "report.json").read_text())
    assert r.returncode == 0 and rep["passed"] is True, (rep["problems"], r.stderr)
    assert rep["cycles"] == 4000


def _cmdline(proc_dir: Path) -> bytes:
    """A process's command line from its interpreter's first argument on (b"" if gone)."""
    try:
        argv = (proc_dir / "cmdline").read_bytes()
    except OSError:
        return b""
    return argv[argv.find(b"drive_hil.cli"):] if b"drive_hil.cli" in argv else b""


def test_a_signal_while_a_node_waits_at_the_start_gate_ends_the_run(tmp_path: Path) -> None:
    """SIGINT to `drive-hil run` while the emulator waits at the start gate for a controller
    still starting (for longer than run's grace before it kills): run opens the gate, the
    emulator ends as interrupted with its results written, exit 130, a report."""
    import signal

    from .helpers import signal_once_it_exists

    env = _slow_controller(tmp_path, 10.0)
    out = tmp_path / "run"
    proc = subprocess.Popen([*netns.unshare_argv(), sys.executable, "-m", "drive_hil.cli",
                             "run", "pmsm_known", "--bus", "udp_multicast:239.74.163.2",
                             "--out", str(out), "--no-plots", "--quiet"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=ROOT, env=env)

    def run_itself() -> int:  # below unshare's shell: the process with run's command line
        (run,) = (int(d.name) for d in Path("/proc").iterdir() if d.name.isdigit()
                  and _cmdline(d).startswith(b"drive_hil.cli\0run\0")
                  and str(out).encode() in _cmdline(d))
        return run

    # the emulator's trace spool: it is built and at (or next to) the gate
    err = signal_once_it_exists(proc, out / "trace.spool", signal.SIGINT, run_itself, 120)
    assert proc.returncode == 130, err
    rep = json.loads((out / "report.json").read_text())
    assert rep["ended_by"] == "interrupted" and "Traceback" not in err, err
    assert json.loads((out / "emulator.json").read_text())["exit_reason"] == "interrupted"
