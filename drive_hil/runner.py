"""Node processes and ``drive-hil run``: two OS processes on one bus, outputs merged.

Each node subcommand (``drive-hil emulator``, ``drive-hil controller``) writes its own results
to the output directory; ``run`` starts both, waits for them with a bound, and merges their
files into ``report.json`` with plots. A node that crashes leaves the other to reach its
bounded end (the emulator's watchdog, the controller's peer timeout), and ``run`` reports it.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import can
import numpy as np

from drive_hil import motors
from drive_hil.config import Scenario
from drive_hil.errors import BusSpecError, LeakRefused
from drive_hil.host import netns
from drive_hil.wire.bus import BusSpec, check_multicast_confined, open_bus, receive_filters
from drive_hil.wire.protocol import Protocol

EMULATOR_JSON = "emulator.json"
CONTROLLER_JSON = "controller.json"
TRACE_NPZ = "trace.npz"


def _write_json(path: Path, data: dict[str, Any]) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, indent=2, default=_json_default) + "\n")
    tmp.replace(path)


def _json_default(o: Any) -> Any:
    if isinstance(o, np.integer | np.floating):
        return o.item()
    if isinstance(o, float):
        return None
    raise TypeError(f"not JSON serializable: {type(o).__name__}")


def write_log(frames: list[tuple[float, int, bytes, bool]], path: Path, channel: str) -> int:
    """Write recorded frames with python-can's logger chosen by the file extension."""
    frames = sorted(frames, key=lambda f: f[0])
    with can.Logger(str(path)) as logger:
        for ts, fid, data, is_rx in frames:
            logger.on_message_received(
                can.Message(timestamp=ts, arbitration_id=fid, data=data, is_extended_id=False,
                            is_rx=is_rx, channel=channel)
            )
    return len(frames)


# ----------------------------------------------------------------------------- node processes


def _filters(sc: Scenario, role: str) -> dict[str, Any]:
    """``run.receive_filters``: the bus opens with the node's filters, so that no foreign
    frame is queued before the node exists."""
    if not sc.run.receive_filters:
        return {}
    p = Protocol(sc.run.axis)
    ids = p.emulator_rx_ids() if role == "emulator" else p.controller_rx_ids()
    return {"can_filters": receive_filters(ids)}


def run_emulator_process(sc: Scenario, spec: BusSpec, out: Path, lan: bool,
                         progress: bool, standalone: bool = False) -> int:
    out.mkdir(parents=True, exist_ok=True)
    bus = open_bus(spec, lan=lan, **_filters(sc, "emulator"))
    try:
        result = motors.emulator_node(sc, bus, progress=progress).run()
    finally:
        bus.shutdown()
    summary = result.summary()
    summary["log_file"] = sc.run.log_file
    summary["pid"] = os.getpid()
    summary["log_frames"] = write_log(result.frames, out / sc.run.log_file, str(spec))
    np.savez_compressed(out / TRACE_NPZ, **result.trace)  # type: ignore[arg-type]
    _write_json(out / EMULATOR_JSON, summary)
    if standalone:
        # run alone (a foreign controller on the bus): the emulator's own verdict and report
        from drive_hil.report import build_report

        problems = [] if result.exit_reason == "finished" else [
            f"emulator ended: {result.exit_reason}"]
        report = build_report(sc, str(spec), json.loads(json.dumps(summary, default=str)),
                              None, result.trace, {"emulator": os.getpid(), "controller": None},
                              result.wall_time_s, problems)
        report["log_file"] = str(out / sc.run.log_file)
        _write_json(out / "report.json", report)
        return 0 if report["passed"] else 1
    return 0 if result.exit_reason == "finished" else 1


def run_controller_process(sc: Scenario, spec: BusSpec, out: Path, lan: bool) -> int:
    out.mkdir(parents=True, exist_ok=True)
    bus = open_bus(spec, lan=lan, **_filters(sc, "controller"))
    try:
        result = motors.controller_node(sc, bus).run()
    finally:
        bus.shutdown()
    summary = result.summary()
    summary["pid"] = os.getpid()
    _write_json(out / CONTROLLER_JSON, summary)
    return 0 if result.exit_reason == "finished" else 1


# ----------------------------------------------------------------------------- drive-hil run


def needs_namespace(spec: BusSpec, lan: bool) -> bool:
    """True when udp_multicast is not yet confined to loopback and --lan was not given."""
    if not spec.is_multicast or lan:
        return False
    try:
        check_multicast_confined(spec.channel)
    except LeakRefused:
        return True
    return False


def reexec_in_namespace(argv: list[str]) -> int:
    """Run this same command again inside a private network namespace; return its status."""
    if os.environ.get(netns.ENV_MARK):
        raise LeakRefused("inside the private namespace, udp_multicast is still not confined")
    netns.probe()
    env = {**os.environ, netns.ENV_MARK: "1"}
    cmd = [*netns.unshare_argv(), sys.executable, "-m", "drive_hil.cli", *argv]
    proc = subprocess.Popen(cmd, env=env)
    try:
        return proc.wait()
    except KeyboardInterrupt:
        proc.send_signal(signal.SIGINT)
        return proc.wait(timeout=30)


def _node_cmd(role: str, sc: Scenario, spec: BusSpec, out: Path, sets: list[str],
              lan: bool) -> list[str]:
    cmd = [sys.executable, "-m", "drive_hil.cli", role, sc.source, "--bus", str(spec),
           "--out", str(out)]
    for s in sets:
        cmd += ["--set", s]
    if lan:
        cmd.append("--lan")
    return cmd


def _describe_exit(role: str, code: int | None) -> str | None:
    if code is None:
        return f"{role} did not exit in time and was killed"
    if code < 0:
        try:
            name = signal.Signals(-code).name
        except ValueError:
            name = str(-code)
        return f"{role} process was killed by {name}"
    if code not in (0, 1):
        return f"{role} process failed with exit status {code}"
    return None


def run_scenario(sc: Scenario, spec: BusSpec, out: Path, sets: list[str], lan: bool,
                 plots: bool, progress: bool, wall_timeout_s: float) -> dict[str, Any]:
    """Start both nodes, wait (bounded), merge their outputs; returns the report."""
    from drive_hil.report import build_report

    if spec.interface == "virtual":
        raise BusSpecError(
            "the virtual interface connects buses inside one process only; `drive-hil run` "
            "starts two processes: use udp_multicast or socketcan"
        )
    out.mkdir(parents=True, exist_ok=True)
    for stale in (EMULATOR_JSON, CONTROLLER_JSON, TRACE_NPZ, "report.json"):
        (out / stale).unlink(missing_ok=True)
    t0 = time.monotonic()
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    ctrl_p = subprocess.Popen(_node_cmd("controller", sc, spec, out, sets, lan), env=env)
    emu_cmd = _node_cmd("emulator", sc, spec, out, sets, lan)
    if progress:
        emu_cmd.append("--progress")
    emu_p = subprocess.Popen(emu_cmd, env=env)
    deadline = t0 + wall_timeout_s
    codes: dict[str, int | None] = {}
    for role, proc in (("emulator", emu_p), ("controller", ctrl_p)):
        try:
            codes[role] = proc.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
            codes[role] = None
    wall = time.monotonic() - t0
    problems = [p for r, c in codes.items() if (p := _describe_exit(r, c))]
    emu = _read_json(out / EMULATOR_JSON)
    ctrl = _read_json(out / CONTROLLER_JSON)
    if emu is None:
        problems.append("the emulator wrote no results")
        report: dict[str, Any] = {"scenario": sc.name, "passed": False, "problems": problems,
                                  "processes": {"emulator": emu_p.pid, "controller": ctrl_p.pid}}
        _write_json(out / "report.json", report)
        return report
    if ctrl is None:
        problems.append("the controller wrote no results")
    elif ctrl.get("exit_reason") != "finished":
        problems.append(f"controller ended: {ctrl.get('exit_reason')}")
    if emu.get("exit_reason") != "finished":
        problems.append(f"emulator ended: {emu.get('exit_reason')}"
                        + (f" ({emu['safe_state']['reason']})" if emu["safe_state"]["entered"]
                           else ""))
    with np.load(out / TRACE_NPZ) as z:
        trace = {k: z[k] for k in z.files}
    report = build_report(sc, str(spec), emu, ctrl, trace,
                          {"emulator": emu_p.pid, "controller": ctrl_p.pid}, wall, problems)
    report["log_file"] = str(out / sc.run.log_file)
    if plots:
        from drive_hil.plots import write_plots

        report["plots"] = [str(p) for p in write_plots(sc, trace, out,
                                                       emu.get("estimates_series"))]
    _write_json(out / "report.json", report)
    return report


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None

