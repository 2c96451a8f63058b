"""Runs that tests/test_run_core.py starts inside a private network namespace (udp_multicast):
``python -m tests.netns_runs CASE OUT``; each prints one JSON line of what it saw."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import msgpack

GROUP, PORT = "239.74.163.2", 43113
ROOT = Path(__file__).resolve().parent.parent


def drive_hil(out: Path, *sets: str, duration: float = 0.3, wall_timeout: float = 600.0,
              scenario: str = "pmsm_seed") -> subprocess.Popen[bytes]:
    cmd = [sys.executable, "-m", "drive_hil.cli", "run", f"scenarios/{scenario}.toml", "--out",
           str(out), "--no-plots", "--quiet", "--set", f"run.duration_s={duration}",
           "--wall-timeout", str(wall_timeout)]
    for s in sets:
        cmd += ["--set", s]
    return subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def children_of(pid: int) -> list[int]:
    out: list[int] = []
    try:
        tasks = list(Path(f"/proc/{pid}/task").iterdir())
    except OSError:  # the process is gone
        return out
    for task in tasks:
        try:
            out += [int(p) for p in (task / "children").read_text().split()]
        except OSError:  # a thread that ended between the listing and the read
            continue
    return out


def node_pid(run: subprocess.Popen[bytes], role: str) -> int:
    end = time.monotonic() + 20
    while time.monotonic() < end:
        for pid in children_of(run.pid):
            try:
                cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
            except OSError:
                continue
            if role.encode() in cmdline:
                return pid
        time.sleep(0.02)
    raise RuntimeError(f"no {role} process")


def wait_running(out: Path, run: subprocess.Popen[bytes]) -> None:
    """Until the emulator streams frames (the handshake is done)."""
    end = time.monotonic() + 30
    while time.monotonic() < end and run.poll() is None:
        spool = out / "frames.spool"
        if spool.exists() and spool.stat().st_size > 200_000:
            return
        time.sleep(0.02)


def garbage(out: Path) -> dict[str, object]:
    """Datagrams that are not python-can frames, sent to the group during a run."""
    run = drive_hil(out, duration=0.5)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 1)
    bad = [b"\xff", b"\x00" * 6000, msgpack.packb([1, 2, 3]),
           msgpack.packb({"arbitration_id": "x", "data": b"1"})]
    wait_running(out, run)
    for datagram in bad:
        sock.sendto(datagram, (GROUP, PORT))
        time.sleep(0.01)
    _, err = run.communicate(timeout=120)
    return {"exit": run.returncode, "stderr": err.decode()[-2000:], "sent": len(bad)}


def logger(out: Path) -> dict[str, object]:
    """python-can's own can.logger on the run's group, beside a run."""
    log = out / "logger.asc"
    lg = subprocess.Popen([sys.executable, "-u", "-m", "can.logger", "-i", "udp_multicast",
                           "-c", GROUP, "-f", str(log)], cwd=ROOT, stdout=subprocess.PIPE,
                          stderr=subprocess.PIPE)
    assert lg.stdout is not None
    # the logger prints this once its socket has joined the group (however slow it starts)
    for line in lg.stdout:
        if line.startswith(b"Connected to"):
            break
    # real time at 1 kHz: a pace python-can's logger keeps up with on a busy host too (its
    # socket keeps the kernel's default buffer; a lockstep run outpaces it when the host is
    # loaded, and the kernel drops what it cannot hold)
    run = drive_hil(out / "run", "run.control_period_s=1e-3", "criteria.miss_rate=1",
                    "plant.max_current_a=65", "criteria.safe_state_allowed=true",
                    duration=1.0, scenario="pmsm_realtime")
    run.communicate(timeout=120)
    time.sleep(0.5)
    lg.send_signal(signal.SIGINT)
    _, err = lg.communicate(timeout=60)
    lines = [ln for ln in log.read_text().splitlines() if " Rx " in ln or " Tx " in ln]
    return {"exit": run.returncode, "logger_frames": len(lines), "logger_err": err.decode()}


def stop(out: Path, sig: str) -> dict[str, object]:
    """SIGINT or SIGTERM to drive-hil run, or its wall timeout, mid-run."""
    if sig == "timeout":
        run = drive_hil(out, duration=60.0, wall_timeout=4.0)
    else:
        run = drive_hil(out, duration=60.0)
    wait_running(out, run)
    kids = children_of(run.pid) if run.poll() is None else []
    t0 = time.monotonic()
    if sig != "timeout":
        run.send_signal(getattr(signal, sig))
    _, err = run.communicate(timeout=120)
    left = [p for p in kids if Path(f"/proc/{p}").exists()
            and Path(f"/proc/{p}/stat").read_text().split()[2] != "Z"]
    return {"exit": run.returncode, "seconds": time.monotonic() - t0, "orphans": left,
            "stderr": err.decode()[-2000:]}


def sigstop(out: Path, role: str) -> dict[str, object]:
    """The same lockstep run twice, the second with ``role`` stopped for 2 s mid-run."""
    a = drive_hil(out / "plain", duration=1.0)
    a.communicate(timeout=120)
    b = drive_hil(out / "stopped", duration=1.0)
    pid = node_pid(b, role)
    wait_running(out / "stopped", b)
    os.kill(pid, signal.SIGSTOP)
    time.sleep(2.0)
    os.kill(pid, signal.SIGCONT)
    b.communicate(timeout=120)
    return {"exit": [a.returncode, b.returncode]}


def overrun(out: Path) -> dict[str, object]:
    """A real-time run at 2 kHz whose emulator is stopped for 50 ms once its loop runs: the
    rig's own overrun (a host that stalls the emulator)."""
    run = drive_hil(out, "run.control_period_s=5e-4", "plant.max_current_a=65", duration=2.0,
                    scenario="pmsm_realtime")
    pid = node_pid(run, "emulator")
    wait_running(out, run)
    os.kill(pid, signal.SIGSTOP)
    time.sleep(0.05)
    os.kill(pid, signal.SIGCONT)
    _, err = run.communicate(timeout=120)
    return {"exit": run.returncode, "stderr": err.decode()[-2000:]}


def group_sigint(out: Path, tries: str) -> dict[str, object]:
    """Ctrl-C as a terminal sends it, to the whole process group of drive-hil run, at a random
    moment of each run (before the loop, inside it, at its end)."""
    import random

    rng = random.Random(int(tries))
    results = []
    for i in range(int(tries)):
        d = out / f"run{i}"
        cmd = [sys.executable, "-m", "drive_hil.cli", "run", "scenarios/pmsm_seed.toml",
               "--out", str(d), "--no-plots", "--quiet", "--set", "run.duration_s=1.0"]
        run = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                               start_new_session=True)  # a group of its own, as a shell's job
        node_pid(run, "emulator")  # from the nodes' start: imports, handshake, loop, end
        time.sleep(rng.uniform(0.0, 3.0))
        with contextlib.suppress(ProcessLookupError):
            os.killpg(run.pid, signal.SIGINT)
        _, err = run.communicate(timeout=120)
        results.append({"exit": run.returncode, "stderr": err.decode()[-500:]})
    return {"runs": results}


def sigkill_run(out: Path) -> dict[str, object]:
    """SIGKILL of drive-hil run mid-run: what is left of its processes 1 s later."""
    run = drive_hil(out, duration=30.0)
    wait_running(out, run)
    kids = children_of(run.pid)
    grandkids = [g for k in kids for g in children_of(k) if Path(f"/proc/{k}").exists()]
    run.kill()
    run.wait()
    time.sleep(1.0)
    left = [p for p in kids + grandkids if Path(f"/proc/{p}").exists()
            and Path(f"/proc/{p}/stat").read_text().split()[2] != "Z"]
    return {"children": len(kids), "left": left}


def startup_order(out: Path, first: str, gap_s: str) -> dict[str, object]:
    """``drive-hil controller`` and ``drive-hil emulator --report`` started as two commands,
    ``first`` one first and the other ``gap_s`` seconds later (the case under test)."""
    bus = f"udp_multicast:{GROUP}"

    def node(role: str) -> subprocess.Popen[bytes]:
        cmd = [sys.executable, "-m", "drive_hil.cli", role, "pmsm_seed", "--bus", bus,
               "--out", str(out / role), "--set", "run.duration_s=0.2"]
        if role == "emulator":
            cmd.append("--report")
        return subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE)

    second = "emulator" if first == "controller" else "controller"
    a = node(first)
    time.sleep(float(gap_s))
    b = node(second)
    outs = {first: a.communicate(timeout=120), second: b.communicate(timeout=120)}
    return {"exit": {first: a.returncode, second: b.returncode},
            "stderr": {r: o[1].decode()[-1000:] for r, o in outs.items()}}


def two_runs(out: Path, second_after_first_runs: str = "") -> dict[str, object]:
    """Two runs in one namespace on one group and axis: started together, or the second once
    the first is seen running. In that case the first is long (60 s simulated) and is stopped
    with SIGINT once the second has ended, so that it surely runs while the second listens,
    however fast or slow the host."""
    a = drive_hil(out / "a", duration=60.0 if second_after_first_runs else 1.0)
    if second_after_first_runs:
        wait_running(out / "a", a)
    b = drive_hil(out / "b", duration=1.0)
    _, err_b = b.communicate(timeout=120)
    if second_after_first_runs and a.poll() is None:
        a.send_signal(signal.SIGINT)
    a.communicate(timeout=120)
    return {"exit": [a.returncode, b.returncode], "stderr_b": err_b.decode()[-2000:]}


if __name__ == "__main__":
    case, out = sys.argv[1], Path(sys.argv[2])
    out.mkdir(parents=True, exist_ok=True)
    args = sys.argv[3:]
    result = {"garbage": garbage, "logger": logger, "stop": stop, "sigstop": sigstop,
              "two_runs": two_runs, "overrun": overrun, "group_sigint": group_sigint,
              "sigkill_run": sigkill_run, "startup_order": startup_order}[case](out, *args)  # type: ignore[operator]
    print(json.dumps(result))
