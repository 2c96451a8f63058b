"""The inverter's switching, averaged over the PWM period: dead time and device drops against
closed forms on a locked rotor, their defaults (the ideal bridge) unchanged, and the settings
that would change nothing refused."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path

import pytest

from drive_hil.emulator.adapters.pmsm import PmsmAdapter
from drive_hil.emulator.adapters.srm import SrmAdapter
from drive_hil.emulator.inverter import leg_error
from drive_hil.errors import ConfigError
from drive_hil.scenario import load_scenario

ROOT = Path(__file__).resolve().parent.parent
LOCKED = ["plant.initial_speed_rpm=0", "run.control_period_s=1e-4", "plant.substeps=4"]


def settle(adapter: object, u: tuple[float, ...], periods: int = 4000) -> tuple[float, ...]:
    step = adapter.stepper()  # type: ignore[attr-defined]
    x = adapter.initial()  # type: ignore[attr-defined]
    for _ in range(periods):
        x = step(x, u)
    return x  # type: ignore[no-any-return]


def locked(adapter_cls: type, scenario: str, sets: list[str]) -> object:
    sc = load_scenario(f"scenarios/{scenario}.toml", [*LOCKED, *sets])
    # a locked rotor: the inertia so large that the speed stays at zero
    sc = dataclasses.replace(sc, motor=dataclasses.replace(
        sc.motor, params=dataclasses.replace(sc.motor.params, j=1e12)))
    return adapter_cls(sc)


@pytest.mark.parametrize(("dead_time_s", "v_sw", "v_d"),
                         [(0.0, 0.0, 0.0), (1e-6, 0.0, 0.0), (0.0, 1.5, 1.0), (5e-7, 1.2, 0.8)])
def test_pmsm_locked_rotor_current_follows_the_averaged_leg_voltages(
        dead_time_s: float, v_sw: float, v_d: float) -> None:
    """u_a = V, u_b = u_c = -V/2 at theta = 0: i_d settles at the alpha voltage the legs
    really apply (phase a's current positive, b's and c's negative), over R_s."""
    a = locked(PmsmAdapter, "pmsm_known", [f"inverter.dead_time_s={dead_time_s}",
                                           f"inverter.v_switch_drop={v_sw}",
                                           f"inverter.v_diode_drop={v_d}"])
    v, v_dc, f_pwm = 6.0, 300.0, 10000.0
    u, _ = a.command(v, -v / 2, -v / 2)  # type: ignore[attr-defined]
    x = settle(a, (*u, 0.0))
    dead_v = dead_time_s * f_pwm * v_dc
    d_a, d_bc = 0.5 + v / v_dc, 0.5 - v / 2 / v_dc
    e_a = leg_error(1.0, d_a, v_dc, dead_v, v_sw, v_d)
    e_bc = leg_error(-1.0, d_bc, v_dc, dead_v, v_sw, v_d)
    assert e_a == -(dead_v + d_a * v_sw + (1 - d_a) * v_d)
    e_alpha = (2 * e_a - 2 * e_bc) / 3
    r_s = a.params.r_s  # type: ignore[attr-defined]
    assert x[0] == pytest.approx((v + e_alpha) / r_s, rel=1e-9)
    assert abs(x[1]) < 1e-9


@pytest.mark.parametrize(("v_sw", "v_d"), [(0.0, 0.0), (1.5, 1.0)])
def test_srm_locked_phase_current_follows_its_half_bridge_drops(v_sw: float, v_d: float) -> None:
    """Phase 1 at u held: I = (u - 2 (d v_sw + (1 - d) v_d)) / r, d = (1 + u / v_dc) / 2."""
    a = locked(SrmAdapter, "srm_load", [f"inverter.v_switch_drop={v_sw}",
                                        f"inverter.v_diode_drop={v_d}"])
    u, v_dc = 12.0, 200.0
    x = settle(a, (u, -v_dc, -v_dc, 0.0), periods=8000)  # 39 time constants
    d = 0.5 * (1 + u / v_dc)
    r = a.params.r  # type: ignore[attr-defined]
    assert x[0] == pytest.approx((u - 2 * (d * v_sw + (1 - d) * v_d)) / r, rel=1e-9)
    assert x[1] == 0.0 and x[2] == 0.0


def test_settings_that_change_nothing_or_make_no_sense_are_refused() -> None:
    with pytest.raises(ConfigError, match="no dead time"):
        load_scenario("scenarios/srm_load.toml", ["inverter.dead_time_s=1e-6"])
    with pytest.raises(ConfigError, match="half a PWM period"):
        load_scenario("scenarios/pmsm_known.toml", ["inverter.dead_time_s=5e-5"])
    r = subprocess.run([sys.executable, "-m", "drive_hil.cli", "describe", "pmsm_known",
                        "--set", "inverter.dead_tme_s=1e-6"], capture_output=True, text=True,
                       cwd=ROOT)
    assert r.returncode == 2 and "did you mean dead_time_s" in r.stderr, r.stderr


def test_the_compiled_engine_leaves_switching_losses_to_the_python_one() -> None:
    from types import SimpleNamespace

    from drive_hil.emulator.engine import compiled_cannot_run

    sc = load_scenario("scenarios/pmsm_known.toml", ["inverter.dead_time_s=1e-6"])
    why = compiled_cannot_run(SimpleNamespace(sc=sc))  # type: ignore[arg-type]
    assert why == "dead time or device drops (the Python engine models them)"


# ---------------------------------------------------------------- trips inside the period

def _peaks_by_hand(adapter: object, x: tuple[float, ...], u: tuple[float, ...], n: int,
                   currents: object) -> tuple[float, float]:
    """The largest |phase current| and |speed| at the ends of n single substeps."""
    one = adapter.__class__(adapter.sc)  # type: ignore[attr-defined]
    one.sc = dataclasses.replace(one.sc, plant=dataclasses.replace(one.sc.plant, substeps=1),
                                 run=dataclasses.replace(one.sc.run, control_period_s=(
                                     one.sc.run.control_period_s / n)))
    step = one.stepper()
    i_peak = w_peak = 0.0
    for _ in range(n):
        x = step(x, u)
        i_peak = max(i_peak, *(abs(v) for v in currents(x)))  # type: ignore[operator]
        w_peak = max(w_peak, abs(one.angle_speed(x)[1]))
    return i_peak, w_peak


@pytest.mark.parametrize("kind", ["pmsm", "srm"])
def test_the_trips_see_the_peak_inside_the_period(kind: str) -> None:
    """A 2 ms period at speed: the phase currents swing inside it. The adapter's peak is the
    largest value at the substeps' ends (as single substeps give it), at least the period
    end's, and the compiled plant reports the same figures bit for bit."""
    from drive_hil.emulator.engine import compiled_module, plant_params

    cls, scenario = (PmsmAdapter, "pmsm_known") if kind == "pmsm" else (SrmAdapter, "srm_load")
    sc = load_scenario(f"scenarios/{scenario}.toml", ["run.control_period_s=2e-3",
                                                      "plant.substeps=16",
                                                      "plant.initial_speed_rpm=1500"])
    a = cls(sc)
    if kind == "pmsm":
        x: tuple[float, ...] = (0.0, 3.0, 1500 * 2 * 3.141592653589793 / 60, 0.2)
        u: tuple[float, ...] = (20.0, -40.0, 0.0)
    else:
        x = (5.0, 0.0, 2.0, 150.0, 0.1)
        u = (50.0, 30.0, -200.0, 0.0)
    y = a.stepper()(x, u)
    end = max(abs(v) for v in a.phase_currents(y))
    assert a.peak[0] >= end and a.peak[0] > 1.0
    assert tuple(a.peak) == _peaks_by_hand(a, x, u, 16, a.phase_currents)
    rt = compiled_module()
    if rt is not None:
        got, i_peak, w_peak = rt.plant_step(kind, plant_params(kind, a.params), 2e-3, 16, x, u,
                                            0.0, True)
        assert got == y and (i_peak, w_peak) == tuple(a.peak)


def test_a_peak_inside_the_period_trips_where_the_samples_would_not() -> None:
    from types import SimpleNamespace

    from drive_hil.emulator.node import EmulatorNode

    entered: list[str] = []
    node = SimpleNamespace(
        plant=SimpleNamespace(phase_currents=lambda x: (1.0, -0.5, -0.5),
                              angle_speed=lambda x: (0.0, 10.0), peak=[31.0, 10.0]),
        i_max=30.0, w_max=300.0, F=SimpleNamespace(OVERCURRENT=1, OVERSPEED=2),
        _enter_safe=lambda t, fault, why: entered.append(why))
    EmulatorNode._trip(node, (0.0,), 0.01)  # type: ignore[arg-type]
    assert entered == ["phase current 31.0 A above 30.0 A"]
    node.plant.peak = [29.0, 10.0]
    EmulatorNode._trip(node, (0.0,), 0.02)  # type: ignore[arg-type]
    assert len(entered) == 1
