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
