"""Closed-loop PMSM runs with known parameters (nodes in threads over a virtual bus)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from drive_hil.config import Scenario
from drive_hil.references import RPM
from drive_hil.report import tracking

from .helpers import run_nodes


def run_in_process(overrides: list[str], channel: str,
                   scenario: str = "pmsm_known") -> tuple[Scenario, Any, Any]:
    return run_nodes(scenario, overrides, channel)


def test_seed_scenario_tracks_speed_and_i_d() -> None:
    sc, e, c = run_in_process([], "cl-seed")
    tr = tracking(sc, e.trace)
    assert e.exit_reason == "finished" and c.exit_reason == "finished"
    assert tr["speed_final_error_rpm"] < sc.criteria.speed_final_error_rpm
    assert tr["i_d_final_error_a"] < sc.criteria.settings.i_d_final_error_a
    # the reference model (eq. 11, zeta = 0.7) overshoots 600 rpm by about 4.6 %
    w = e.trace["omega_m"] / RPM
    t = e.trace["t"]
    peak = w[t < 0.1].max()
    assert 615 < peak < 640


def test_without_integral_the_load_leaves_the_predicted_steady_error() -> None:
    """With T_L unestimated and k_w0 = 0, steady state of eq. 10 gives
    k_w1 e_w + k_w2 y2 = 0 with y2 = (n_p/j) T_L, i.e. e_mech = -k_w2 T_L / (j k_w1)."""
    sc, e, _ = run_in_process(["controller.k_w0=0", "run.duration_s=0.4"], "cl-noint")
    p = sc.plant_params()
    c = sc.controller.settings
    expected_rpm = -c.k_w2 * sc.load.torque_nm / (p.j * c.k_w1) / RPM
    t, w = e.trace["t"], e.trace["omega_m"] / RPM
    steady = w[t > 0.35].mean() - sc.reference.speed_rpm
    assert steady == pytest.approx(expected_rpm, rel=0.03)
    # and before the load the same law tracks: the error is the load's, not the law's
    before = w[(t > 0.08) & (t < 0.1)].mean() - sc.reference.speed_rpm
    assert abs(before) < 1.0


def test_lockstep_runs_are_reproducible_bit_for_bit() -> None:
    _, e1, _ = run_in_process(["run.duration_s=0.05"], "cl-rep1")
    _, e2, _ = run_in_process(["run.duration_s=0.05"], "cl-rep2")
    for k in e1.trace:
        assert np.array_equal(e1.trace[k], e2.trace[k]), k


def test_i_d_follows_a_different_command() -> None:
    sc, e, _ = run_in_process(["reference.i_d_a=-2.0", "run.duration_s=0.1",
                               "load.kind=none"], "cl-id")
    tr = tracking(sc, e.trace)
    assert tr["i_d_final_error_a"] < 0.05
    assert e.trace["i_d"][-1] == pytest.approx(-2.0, abs=0.05)


def test_answers_to_queued_start_up_offers_are_counted_apart_not_as_stale() -> None:
    """A controller that comes up after three offers of sample 0 are queued for it answers
    each, as docs/protocol.md asks; the emulator takes the first, and counts the others as
    start-up answers, not as stale commands."""
    import threading
    import time

    import can

    from drive_hil import motors
    from drive_hil.scenario import load_scenario

    sc = load_scenario("scenarios/pmsm_known.toml", ["run.duration_s=0.02"])
    eb = can.Bus(interface="virtual", channel="startup-answers")
    cb = can.Bus(interface="virtual", channel="startup-answers")
    try:
        controller = motors.controller_node(sc, cb)
        emulator = motors.emulator_node(sc, eb)
        out: dict[str, Any] = {}
        t = threading.Thread(target=lambda: out.setdefault("e", emulator.run()))
        t.start()
        queue = cb.queue  # type: ignore[attr-defined]  # python-can's VirtualBus
        end = time.monotonic() + 30
        while queue.qsize() < 9 and time.monotonic() < end:  # 3 offers: status + 2 sensors
            time.sleep(0.005)
        c = controller.run()
        t.join(timeout=60)
    finally:
        eb.shutdown()
        cb.shutdown()
    e = out["e"]
    assert e.exit_reason == "finished" and c.exit_reason == "finished"
    assert e.rx_counters.startup_answers >= 2
    assert e.rx_counters.stale_command == 0
