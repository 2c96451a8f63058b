"""Shared by the tests: both nodes in one process, in threads, on a virtual bus."""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

import can

from drive_hil import motors
from drive_hil.config import Scenario
from drive_hil.scenario import load_scenario


def virtual_bus(channel: str) -> can.BusABC:
    return can.Bus(interface="virtual", channel=channel)


def run_nodes(scenario: str | Scenario, overrides: list[str], channel: str,
              intruder: Callable[[str], None] | None = None,
              bus: Callable[[str], Any] = virtual_bus,
              nodes: dict[str, Any] | None = None) -> tuple[Scenario, Any, Any]:
    """Emulator in this thread, controller in another, ``intruder(channel)`` in a third, each
    on its own ``bus(channel)``; returns (scenario, emulator result, controller result).
    ``nodes`` (if given) receives the controller node under "controller", to look inside."""
    sc = (scenario if isinstance(scenario, Scenario)
          else load_scenario(f"scenarios/{scenario}.toml", overrides))
    eb = bus(channel)
    cb = bus(channel)
    out: dict[str, Any] = {}
    # both nodes are built (and have set their receive filters) before any frame flies
    controller = motors.controller_node(sc, cb)
    emulator = motors.emulator_node(sc, eb)
    if nodes is not None:
        nodes["controller"] = controller
    try:
        t = threading.Thread(target=lambda: out.setdefault("c", controller.run()))
        t.start()
        it = None
        if intruder is not None:
            it = threading.Thread(target=intruder, args=(channel,), daemon=True)
            it.start()
        e = emulator.run()
        t.join(timeout=120)
        if it is not None:
            it.join(timeout=30)
    finally:
        for b in (eb, cb):
            b.close() if hasattr(b, "close") else b.shutdown()
    return sc, e, out["c"]


def against_a_foreign_controller(sc: Scenario, channel: str) -> tuple[Any, Any]:
    """The emulator alone (drive_hil.api with only an emulator bus), against drive-hil's
    controller on a bus of its own, standing for a controller under test: it applies no
    fault (a controller under test would not). Returns (report, controller node)."""
    import dataclasses

    from drive_hil.api import run_in_process

    eb, cb = virtual_bus(channel), virtual_bus(channel)
    try:
        foreign = motors.controller_node(dataclasses.replace(sc, faults=()), cb)
        t = threading.Thread(target=foreign.run, daemon=True)
        t.start()
        rep = run_in_process(sc, emulator_bus=eb)
        t.join(timeout=30)
    finally:
        eb.shutdown()
        cb.shutdown()
    return rep, foreign


def skip_if_the_rig_overran(rep: dict[str, Any]) -> None:
    """A real-time test is a verdict on the controller and the protocol, judged against the
    rig's own overruns: when the host stalled the rig past run.max_overrun_rate, the run says
    so (ended_by rig_overrun, exit 3) and the test skips with that reason, never fails."""
    import pytest

    if rep.get("ended_by") == "rig_overrun":
        rig = [p for p in rep.get("problems", []) if p.startswith("rig:")]
        pytest.skip(f"the host stalled the rig: {rig[0] if rig else 'rig_overrun'}")
    # samples the rig published late, or the host delivered late: the run says so
    # (report.late_sample_problems) and judges nothing that would blame the controller
    late = [p for p in rep.get("problems", [])
            if "published late" in p or "reached the controller late" in p]
    if late and rep.get("failed_side") in ("rig", "bus"):
        pytest.skip(f"the host delayed samples: {late[0]}")


def signal_once_it_exists(proc: Any, path: Any, signum: int,
                          target: Callable[[], int] | None = None,
                          wait_s: float = 300.0) -> str:
    """Wait (at most ``wait_s``) until ``path`` exists, send ``signum`` to the process
    ``target`` names (default: ``proc``), and return ``proc``'s stderr once it has ended (two
    minutes at most); ``proc`` never outlives this."""
    import os
    import time

    try:
        end = time.monotonic() + wait_s
        while not path.exists() and time.monotonic() < end:
            time.sleep(0.02)
        os.kill(target() if target is not None else proc.pid, signum)
        _, err = proc.communicate(timeout=120)
        return str(err)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def run_example_controller(tmp_path: Any, scenario: str, sets: list[str],
                           emulator_sets: tuple[str, ...] | list[str] = (),
                           controller_prefix: tuple[str, ...] = ()
                           ) -> tuple[Any, dict[str, Any]]:
    """examples/python_controller (the DBC and `describe --json` of ``scenario`` with
    ``sets`` only) against `drive-hil emulator` alone (``sets`` and ``emulator_sets``), in a
    private network namespace; returns (the shell's CompletedProcess, report.json). The
    shell prints "ctrl=C emu=E", both exit statuses. ``controller_prefix`` runs the
    controller under a command such as ``chrt -f 5``."""
    import json
    import shlex
    import subprocess
    import sys
    from pathlib import Path

    from drive_hil.host import netns

    root = Path(__file__).resolve().parent.parent
    cli = [sys.executable, "-m", "drive_hil.cli"]
    sheet, dbc = tmp_path / "motor.json", tmp_path / "drive.dbc"
    sheet.write_text(subprocess.run([*cli, "describe", scenario, "--json", *sets],
                                    capture_output=True, text=True, timeout=120,
                                    cwd=root, check=True).stdout)
    subprocess.run([*cli, "dbc", "--scenario", scenario, "-o", str(dbc)], timeout=120,
                   cwd=root, check=True, capture_output=True)
    group = "239.74.163.2"
    emu = shlex.join([*cli, "emulator", scenario, *sets, *emulator_sets, "--bus",
                      f"udp_multicast:{group}", "--report", "--out", str(tmp_path / "run")])
    example = root / "examples" / "python_controller" / "controller.py"
    ctrl = shlex.join([*controller_prefix, sys.executable, str(example), "--dbc", str(dbc),
                       "--datasheet", str(sheet), "--interface", "udp_multicast",
                       "--channel", group])
    script = f"{emu} & {ctrl}; c=$?; wait $!; e=$?; echo ctrl=$c emu=$e"
    r = subprocess.run([*netns.unshare_argv(), "sh", "-c", script], capture_output=True,
                       text=True, timeout=300, cwd=root)
    report = tmp_path / "run" / "report.json"
    return r, (json.loads(report.read_text()) if report.exists() else {})
