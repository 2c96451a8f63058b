"""The PMSM behind its bridge when the outputs are off: every switch open (the freewheeling
diodes: discontinuous conduction, rectification above the DC link) or the active short
circuit. Checked against closed-form solutions, the energy balance, convergence through zero
crossings inside a step, the compiled engine bit for bit, and in a run's safe state."""

from __future__ import annotations

import dataclasses
import itertools
import math
import random
from pathlib import Path

import numpy as np
import pytest

from drive_hil import api
from drive_hil.emulator.plant import pmsm, pmsm_open
from drive_hil.models.pmsm import PmsmParams
from drive_hil.units import RPM

P = PmsmParams()
DT = 1e-4


def coast(v_dc: float, x: tuple[float, float, float, float], seconds: float, p: PmsmParams = P,
          substeps: int = 10, t_load: float = 0.0) -> tuple[list[tuple[float, ...]], list[float]]:
    step = pmsm_open.make_open_stepper(p, v_dc, DT, substeps)
    energy = [0.0] * 4
    xs = [x]
    for _ in range(round(seconds / DT)):
        x = step(x, t_load, energy)
        xs.append(x)
    return xs, energy


def phase_currents(x: tuple[float, ...]) -> tuple[float, float, float]:
    return pmsm_open._phase_currents(pmsm_open._Machine(P, 300.0), x)  # type: ignore[arg-type]


def balance_error(xs: list[tuple[float, ...]], energy: list[float], p: PmsmParams = P) -> float:
    """|energy in - (copper + magnetic + kinetic + friction + load)|, relative to the larger
    of the energy in and the kinetic energy's change."""
    x0, x1 = xs[0], xs[-1]
    magnetic = pmsm.magnetic_energy(x1[0], x1[1], p) - pmsm.magnetic_energy(x0[0], x0[1], p)
    kinetic = 0.5 * p.j * (x1[2] ** 2 - x0[2] ** 2)
    rest = energy[1] + magnetic + kinetic + energy[2] + energy[3]
    return abs(energy[0] - rest) / max(abs(energy[0]), abs(kinetic))


def test_open_at_600_rpm_the_currents_die_and_the_rotor_coasts_on_friction() -> None:
    """300 V against a line-to-line back-EMF of 87 V: the diodes return the winding's energy
    to the DC link, then block; no torque, the speed decays as exp(-B t / J)."""
    xs, energy = coast(300.0, (1.0, 5.0, 600 * RPM, 0.3), 0.2)
    at_zero = next(k for k, x in enumerate(xs) if max(map(abs, phase_currents(x))) < 0.01)
    assert at_zero * DT <= 2e-3
    w0 = xs[at_zero][2]
    for k in range(at_zero, len(xs)):
        expected = w0 * math.exp(-P.b / P.j * (k - at_zero) * DT)
        assert xs[k][2] == pytest.approx(expected, rel=0.005)
        assert xs[k][0] == 0.0 and xs[k][1] == 0.0  # blocked: exactly no current
    assert energy[0] < 0  # the winding's stored energy went back into the DC link
    assert balance_error(xs, energy) < 1e-6


def test_below_the_back_emf_the_bridge_rectifies_and_brakes() -> None:
    """60 V against 87 V line to line: current flows through the diodes into the DC link
    (discontinuous: the phases take turns), the rotor brakes, and the energy balance holds."""
    xs, energy = coast(60.0, (0.0, 0.0, 600 * RPM, 0.0), 0.02)
    peak = max(max(map(abs, phase_currents(x))) for x in xs)
    assert peak > 1.0
    friction_only = 600 * RPM * math.exp(-P.b / P.j * 0.02)
    assert xs[-1][2] < 0.8 * friction_only
    assert energy[0] < -0.5  # joules into the DC link
    blocked = sum(1 for x in xs if min(map(abs, phase_currents(x))) < 1e-9)
    assert 0 < blocked < len(xs)  # one phase at zero some of the time: discontinuous
    assert balance_error(xs, energy) < 1e-6


def test_an_open_bridge_never_drives_a_current_its_diodes_cannot_carry() -> None:
    """Below the back-EMF nothing flows from rest; with v_dc above it the currents only decay
    (never grow past where they started)."""
    xs, _ = coast(300.0, (0.0, 0.0, 600 * RPM, 1.0), 0.05)
    assert all(x[0] == 0.0 and x[1] == 0.0 for x in xs)
    xs, _ = coast(300.0, (-3.0, 4.0, 300 * RPM, 2.0), 0.005)
    peaks = [max(map(abs, phase_currents(x))) for x in xs]
    assert all(b <= a + 1e-12 for a, b in itertools.pairwise(peaks))


def test_zero_crossings_inside_a_step_keep_the_rk4_order() -> None:
    """Rectification at 60 V: currents cross zero inside substeps all the time. Halving the
    substep shrinks the error about 16-fold (fourth order), against a fine solution."""
    x0 = (0.0, 0.0, 600 * RPM, 0.0)
    ref, _ = coast(60.0, x0, 0.004, substeps=256)
    errs = []
    for n in (4, 8, 16):
        xs, _ = coast(60.0, x0, 0.004, substeps=n)
        errs.append(max(abs(a - b) for a, b in zip(xs[-1], ref[-1], strict=True)))
    # fourth order gives 16 (measured 15.7 and 15.1); third order would give 8
    assert errs[0] / errs[1] > 12 and errs[1] / errs[2] > 12, errs


def test_short_circuit_brakes_with_the_analytic_torque() -> None:
    """The zero voltage vector at a held speed (a huge inertia): the steady currents and the
    braking torque of the active short circuit in closed form."""
    p = dataclasses.replace(P, j=1e6)
    we = p.n_p * 600 * RPM
    den = p.r_s ** 2 + we * we * p.l_d * p.l_q
    i_q = -we * p.psi_m * p.r_s / den
    i_d = -we * we * p.l_q * p.psi_m / den
    torque = 1.5 * p.n_p * (p.psi_m * i_q + (p.l_d - p.l_q) * i_d * i_q)
    step = pmsm.make_stepper(p, DT, 10)
    x: tuple[float, ...] = (0.0, 0.0, 600 * RPM, 0.0)
    for _ in range(2000):  # 0.2 s: fifty electrical time constants
        x = step(x, (0.0, 0.0, 0.0))  # type: ignore[arg-type]
    assert pmsm.torque(x[0], x[1], p) == pytest.approx(torque, rel=0.01)
    assert torque < 0


def test_the_compiled_open_bridge_equals_the_python_one_bit_for_bit() -> None:
    from drive_hil.emulator.engine import compiled_module, plant_params

    rt = compiled_module()
    if rt is None:
        pytest.skip("the compiled engine is not built here")
    rng = random.Random(7)
    for v_dc in (300.0, 60.0, 20.0):
        step = pmsm_open.make_open_stepper(P, v_dc, DT, 4)
        for n in range(60):
            x = (rng.uniform(-10, 10), rng.uniform(-10, 10), rng.uniform(-300, 300),
                 rng.uniform(-10, 10))
            if n % 3 == 0:
                x = (0.0, 0.0, x[2], x[3])
            t_load = rng.uniform(-2, 2)
            for _ in range(4):
                y = step(x, t_load)
                assert rt.plant_step("pmsm", plant_params("pmsm", P), DT, 4, x,
                                     (math.nan, math.nan, t_load), v_dc) == y
                x = y


def scripted_controller(channel: str, off_from_s: float, dt: float) -> None:
    """A controller under test that drives 55 V along the q axis (from the encoder's
    angle), then answers every sample from ``off_from_s`` on with OutputEnable = 0 (the
    outputs off), until the run ends."""
    import can

    from drive_hil.wire.protocol import Protocol

    p = Protocol(0, frame_format="classic")
    i_seq, i_angle = p.encoder.index["SampleSeq"], p.encoder.index["RotorAngle"]
    bus = can.Bus(interface="virtual", channel=channel)
    counter = 0
    try:
        while True:
            msg = bus.recv(2.0)
            if msg is None:
                return  # the emulator finished
            if msg.arbitration_id != p.encoder.frame_id:
                continue
            _, values = p.encoder.check(bytes(msg.data))
            if values is None:
                continue
            seq = int(values[i_seq])
            on = seq * dt < off_from_s
            th = P.n_p * float(values[i_angle])
            u_alpha, u_beta = -55.0 * math.sin(th) * on, 55.0 * math.cos(th) * on
            data = p.command.pack(counter, AnswersSeq=seq, Voltage_a=u_alpha,
                                  Voltage_b=-0.5 * u_alpha + 0.8660254 * u_beta,
                                  Voltage_c=-0.5 * u_alpha - 0.8660254 * u_beta,
                                  OutputEnable=int(on))
            counter = (counter + 1) % 15
            bus.send(can.Message(arbitration_id=p.command.frame_id, data=bytes(data),
                                 is_extended_id=False))
    finally:
        bus.shutdown()


@pytest.mark.parametrize("safe_state", ["open", "short"])
def test_outputs_off_in_a_run_are_the_bridge_the_scenario_names(safe_state: str,
                                                                 tmp_path: Path) -> None:
    """OutputEnable = 0 from 20 ms on, at 600 rpm: with every switch open the currents die
    within 2 ms and the rotor coasts on friction alone; the active short circuit brakes."""
    import threading

    import can

    channel = f"bridge-{safe_state}-{id(tmp_path)}"
    emulator_bus = can.Bus(interface="virtual", channel=channel)
    t = threading.Thread(target=scripted_controller, args=(channel, 0.02, 1e-4), daemon=True)
    t.start()
    try:
        rep = api.run_in_process(
            "pmsm_known", emulator_bus=emulator_bus, out=tmp_path,
            overrides=["run.duration_s=0.08", "plant.initial_speed_rpm=600",
                       f"plant.safe_state={safe_state}", "criteria.safe_state_allowed=true"])
    finally:
        emulator_bus.shutdown()
    t.join(10)
    assert rep["ended_by"] == "finished" and rep.cycles == 800, rep.problems
    assert rep["emulator"]["safe_state"]["entered"] is False
    tr = np.load(tmp_path / "trace.npz")
    time = np.asarray(tr["t"])
    current = np.hypot(tr["i_d"], tr["i_q"])
    assert current[(time > 0.015) & (time < 0.02)].min() > 0.5  # it was driven
    after = time >= 0.02 + 2e-3 + 1e-4  # the command of sample k acts from k + 1
    if safe_state == "open":
        assert current[after].max() < 0.01
        assert np.abs(np.asarray(tr["t_e"])[after]).max() < 1e-9
        w = np.asarray(tr["omega_m"])[after]
        expected = w[0] * np.exp(-P.b / P.j * (time[after] - time[after][0]))
        assert np.allclose(w, expected, rtol=0.005)
    else:
        w = np.asarray(tr["omega_m"])[after]
        # braked to a stop within 60 ms (friction alone would keep 99.6 % of the speed)
        assert np.abs(w[-200:]).max() < 0.1 * w[0]
        assert np.asarray(tr["t_e"])[after][:30].max() < 0
