"""The PMSM plant against analytic solutions and conservation of energy."""

from __future__ import annotations

import dataclasses
import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from drive_hil.emulator.inverter import limit_star_voltage
from drive_hil.emulator.plant import pmsm
from drive_hil.models.transforms import (
    abc_to_dq,
    clarke,
    dq_to_abc,
    inverse_clarke,
    inverse_park,
    park,
)

P = pmsm.PmsmParams()
finite = st.floats(min_value=-1e3, max_value=1e3, allow_nan=False)
angle = st.floats(min_value=-20.0, max_value=20.0, allow_nan=False)


@pytest.mark.parametrize("axis", ["d", "q"])
def test_locked_rotor_rl_step_matches_exponential(axis: str) -> None:
    # enormous inertia: the rotor stays at theta = 0, so d = alpha, q = beta
    p = dataclasses.replace(P, j=1e12)
    u = 10.0
    inductance = p.l_d if axis == "d" else p.l_q
    tau = inductance / p.r_s
    x: pmsm.State = (0.0, 0.0, 0.0, 0.0)
    dt = 1e-4
    inp = (u, 0.0, 0.0) if axis == "d" else (0.0, u, 0.0)
    idx = pmsm.I_D if axis == "d" else pmsm.I_Q
    worst = 0.0
    for k in range(1, 200):
        x = pmsm.step(x, inp, p, dt, substeps=2)
        exact = u / p.r_s * (1.0 - math.exp(-k * dt / tau))
        worst = max(worst, abs(x[idx] - exact))
    assert worst < 1e-6 * u / p.r_s
    assert abs(x[1 - idx]) < 1e-9  # no cross coupling at standstill


def test_energy_balance_over_an_acceleration() -> None:
    """Electrical energy in = copper loss + change of magnetic energy + kinetic energy
    + friction loss + work against the load."""
    p = P
    x: pmsm.State = (0.0, 0.0, 0.0, 0.0)
    dt, n = 1e-5, 20000
    t_load = 0.3
    e_in = e_cu = e_fr = e_load = 0.0
    for k in range(n):
        theta_e = p.n_p * x[3]
        # a rotating voltage vector leading the rotor: accelerates the machine
        u_d, u_q = 2.0, 40.0 + 0.01 * k
        ua, ub = inverse_park(u_d, u_q, theta_e)
        x0 = x
        x = pmsm.step(x, (ua, ub, t_load), p, dt, substeps=1)
        # trapezoidal quadrature of the powers over the step
        pin = 0.0
        for xs in (x0, x):
            te = p.n_p * xs[3]
            ud, uq = park(ua, ub, te)
            pin += pmsm.electrical_power(ud, uq, xs[0], xs[1])
        e_in += 0.5 * dt * pin
        e_cu += 0.5 * dt * sum(1.5 * p.r_s * (xs[0] ** 2 + xs[1] ** 2) for xs in (x0, x))
        e_fr += 0.5 * dt * sum(p.b * xs[2] ** 2 for xs in (x0, x))
        e_load += t_load * (x[3] - x0[3])
    e_mag = pmsm.magnetic_energy(x[0], x[1], p)
    e_kin = 0.5 * p.j * x[2] ** 2
    assert x[2] > 10.0, "the test must actually accelerate the rotor"
    balance = e_in - (e_cu + e_mag + e_kin + e_fr + e_load)
    assert abs(balance) < 1e-4 * e_in


def test_torque_constant_and_steady_speed() -> None:
    assert pmsm.torque(0.0, 1.0, P) == pytest.approx(1.5 * P.n_p * P.psi_m)
    # reluctance torque: l_d < l_q, so negative i_d adds torque at positive i_q
    assert pmsm.torque(-1.0, 1.0, P) > pmsm.torque(0.0, 1.0, P)


def test_no_load_back_emf_is_omega_psi() -> None:
    # spinning rotor, open circuit (currents held at zero by a huge resistance is not the
    # model; instead check the derivative): di_q/dt = -omega_e psi_m / l_q at zero current
    omega_m = 50.0
    d = pmsm.derivatives((0.0, 0.0, omega_m, 0.0), (0.0, 0.0, 0.0), P)
    assert d[pmsm.I_Q] == pytest.approx(-P.n_p * omega_m * P.psi_m / P.l_q)
    assert d[pmsm.THETA_M] == omega_m


@given(finite, finite, finite)
def test_clarke_round_trip_without_zero_sequence(a: float, b: float, c: float) -> None:
    z = (a + b + c) / 3.0
    ra, rb, rc = inverse_clarke(*clarke(a, b, c))
    assert ra == pytest.approx(a - z, abs=1e-9)
    assert rb == pytest.approx(b - z, abs=1e-9)
    assert rc == pytest.approx(c - z, abs=1e-9)


@given(finite, finite, angle)
def test_park_round_trip(d: float, q: float, th: float) -> None:
    rd, rq = abc_to_dq(*dq_to_abc(d, q, th), th)
    assert rd == pytest.approx(d, abs=1e-9)
    assert rq == pytest.approx(q, abs=1e-9)


def test_park_aligns_d_with_phase_a_at_zero() -> None:
    assert abc_to_dq(1.0, -0.5, -0.5, 0.0) == pytest.approx((1.0, 0.0))
    # 90 electrical degrees later the same currents lie on -q
    assert abc_to_dq(1.0, -0.5, -0.5, math.pi / 2) == pytest.approx((0.0, -1.0), abs=1e-12)


def test_inverter_limits_to_linear_svpwm_circle() -> None:
    v_dc = 300.0
    ua, ub, sat = limit_star_voltage(*dq_to_abc(0.0, 500.0, 0.3), v_dc)
    assert sat
    assert math.hypot(ua, ub) == pytest.approx(v_dc / math.sqrt(3))
    ua, ub, sat = limit_star_voltage(10.0, -5.0, -5.0, v_dc)
    assert not sat and (ua, ub) == pytest.approx((10.0, 0.0))


def test_bad_parameters_are_rejected() -> None:
    with pytest.raises(ValueError, match="r_s"):
        pmsm.PmsmParams(r_s=-1.0)
    with pytest.raises(ValueError, match="n_p"):
        pmsm.PmsmParams(n_p=0)


@given(st.tuples(finite, finite, st.floats(-500, 500), angle),
       st.tuples(st.floats(-300, 300), st.floats(-300, 300), st.floats(-20, 20)),
       st.integers(1, 4))
def test_fast_stepper_equals_reference_rk4(x, u, substeps: int) -> None:  # type: ignore[no-untyped-def]
    fast = pmsm.make_stepper(P, 1e-4, substeps)(x, u)
    ref = pmsm.step(x, u, P, 1e-4, substeps)
    for a, b in zip(fast, ref, strict=True):
        assert a == pytest.approx(b, rel=1e-12, abs=1e-9)


@given(st.tuples(finite, finite, st.floats(-500, 500), angle),
       st.tuples(st.floats(-300, 300), st.floats(-300, 300), st.floats(-20, 20)),
       st.integers(1, 4))
def test_the_generic_rk4_stepper_is_the_pmsms_rk4(x, u, substeps: int) -> None:  # type: ignore[no-untyped-def]
    """rk4_stepper, what a new kind uses, against the PMSM's own RK4 over derivatives."""
    from drive_hil.emulator.plant.rk4 import rk4_stepper

    generic = rk4_stepper(pmsm.derivatives, P, 1e-4, substeps)(x, u)
    ref = pmsm.step(x, u, P, 1e-4, substeps)
    for a, b in zip(generic, ref, strict=True):
        assert a == pytest.approx(b, rel=1e-12, abs=1e-9)


def test_the_generic_rk4_stepper_refuses_a_bad_step() -> None:
    from drive_hil.emulator.plant.rk4 import rk4_stepper

    with pytest.raises(ValueError, match="substep"):
        rk4_stepper(pmsm.derivatives, P, 1e-4, 0)
