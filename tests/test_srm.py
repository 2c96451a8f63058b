"""The SRM of seed 000: plant physics, commutators, the regressor, closed loop over CAN."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drive_hil.controller.laws.srm import shares
from drive_hil.controller.laws.srm_adaptive import (
    LAWS,
    SrmAdaptive,
    StepTerms,
    alpha_model,
    phase_terms,
    physical,
    regressor,
    true_parameters,
)
from drive_hil.emulator.plant import srm
from drive_hil.models.srm import SrmModel
from drive_hil.motors.srm import torque_ripple
from drive_hil.report import estimates as report_estimates
from drive_hil.report import tracking

from .helpers import run_nodes

P = srm.SrmParams()


def test_inductance_profile_and_its_derivative() -> None:
    th = np.linspace(0, 2 * math.pi, 721)
    lv = np.array([srm.inductance(t, P) for t in th])
    assert lv.min() > 0
    # unaligned (theta_j = 0) is the minimum of the fundamental, aligned (pi) the maximum
    assert srm.inductance(0.0, P) == pytest.approx(P.psi_s * (P.a0 - P.a1 - P.a2 - P.a3))
    assert srm.inductance(math.pi, P) == pytest.approx(P.psi_s * (P.a0 + P.a1 - P.a2 + P.a3))
    assert abs(th[np.argmax(lv)] - math.pi) < 0.3
    # dL/dtheta (mechanical) against a finite difference of L(n_r theta)
    for theta in np.linspace(0.0, 1.5, 13):
        h = 1e-6
        fd = (srm.inductance(P.n_r * (theta + h), P) - srm.inductance(P.n_r * (theta - h), P)) \
            / (2 * h)
        assert srm.d_inductance(P.n_r * theta, P) == pytest.approx(fd, rel=1e-5, abs=1e-9)


def test_energy_balance() -> None:
    """Electrical energy in = copper loss + change of magnetic energy + mechanical work
    (T_e omega, with linear magnetics)."""
    x: srm.State = (5.0, 3.0, 8.0, 20.0, 0.1)
    u = (60.0, 40.0, 30.0, 0.0)
    dt, n = 2e-6, 20000
    e_in = e_cu = e_mech = 0.0
    w0 = srm.magnetic_coenergy_terms(x, P)
    for _ in range(n):
        x0 = x
        x = srm.step(x, u, P, dt, 1)
        assert min(x[:3]) > 0, "the test must stay away from the clamp"
        for xs, wgt in ((x0, 0.5), (x, 0.5)):
            e_in += wgt * dt * sum(u[k] * xs[k] for k in range(3))
            e_cu += wgt * dt * P.r * sum(xs[k] ** 2 for k in range(3))
            e_mech += wgt * dt * srm.torque(xs, P) * xs[srm.OMEGA]
    d_mag = srm.magnetic_coenergy_terms(x, P) - w0
    assert abs(e_in - (e_cu + d_mag + e_mech)) < 1e-4 * e_in


def test_current_is_clamped_at_zero_by_the_diodes() -> None:
    x: srm.State = (3.0, 0.0, 0.0, 10.0, 0.2)
    for _ in range(400):
        x = srm.step(x, (-200.0, -200.0, -200.0, 0.0), P, 1e-4, 2)
        assert min(x[:3]) >= 0.0
    assert x[0] == 0.0


@given(st.tuples(st.floats(0, 40), st.floats(0, 40), st.floats(0, 40), st.floats(-50, 50),
                 st.floats(-3, 3)),
       st.tuples(st.floats(-200, 200), st.floats(-200, 200), st.floats(-200, 200),
                 st.floats(-40, 40)))
@settings(max_examples=100)
def test_fast_stepper_equals_the_reference(x, u) -> None:  # type: ignore[no-untyped-def]
    a = srm.make_stepper(P, 1e-4, 2)(x, u)
    b = srm.step(x, u, P, 1e-4, 2)
    for v, w in zip(a, b, strict=True):
        assert v == pytest.approx(w, rel=1e-9, abs=1e-9)


@pytest.mark.parametrize("commutator", ["simple", "balanced"])
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_commutated_phases_produce_torque_of_the_commanded_sign(commutator: str,
                                                                 sign: float) -> None:
    m = SrmModel.of(P)
    for theta in np.linspace(0, 2 * math.pi / P.n_r, 97):
        s, _ = shares(float(theta), sign, m, commutator, math.radians(60))
        assert sum(s) == pytest.approx(1.0)
        for k in range(3):
            if s[k] > 0:
                dl = m.dl(P.n_r * theta - k * srm.PHASE_SHIFT)
                assert dl * sign >= 0, (theta, k)


def test_regressor_against_a_finite_difference_of_alpha() -> None:
    """d alpha/dt = P' W along a trajectory of the parameterized model itself."""
    m = SrmModel.of(P.matched)
    p = true_parameters(m)
    pf, pg = p[2:10] / p[0], p[10:14] / p[0]

    def deriv(x: np.ndarray, u: tuple[float, float, float]) -> np.ndarray:
        terms = phase_terms(x[4], x[3], tuple(x[:3]), m.n_r)
        di = [float(pf @ f + (pg @ g) * uk) for (_, _, f, g), uk in zip(terms, u, strict=True)]
        return np.array([*di, alpha_model(p, x[4], x[3], tuple(x[:3]), m.n_r), x[3]])

    x = np.array([5.0, 12.0, 0.5, 20.0, 0.4])
    u = (30.0, -50.0, 10.0)
    for _ in range(40):
        a0 = alpha_model(p, x[4], x[3], tuple(x[:3]), m.n_r)
        h = 1e-7
        xs = x + h * deriv(x, u)
        fd = (alpha_model(p, xs[4], xs[3], tuple(xs[:3]), m.n_r) - a0) / h
        analytic = float(p @ regressor(x[4], x[3], a0, tuple(x[:3]), u, m.n_r))
        assert analytic == pytest.approx(fd, rel=1e-3, abs=1e-3)
        # the controller's vectorized P_f' f_j is the per-phase one
        terms = phase_terms(x[4], x[3], tuple(x[:3]), m.n_r)
        fast = StepTerms(x[4], x[3], a0, tuple(x[:3]), m.n_r).drift(pf)
        assert fast == pytest.approx([float(pf @ f) for _, _, f, _ in terms], rel=1e-12,
                                     abs=1e-9)
        x = x + 1e-4 * deriv(x, u)
    # and the physical parameters come back out of the vector
    got = physical(p)
    assert got["r"] == pytest.approx(m.r) and got["J"] == pytest.approx(m.j)
    assert got["c0"] == pytest.approx(m.c0) and got["c1"] == pytest.approx(m.c1)


def run_srm(overrides: list[str], channel: str, scenario: str = "srm_trapezoid"
            ) -> tuple[Any, Any, Any]:
    return run_nodes(scenario, overrides, channel)


@pytest.mark.slow
def test_balanced_commutator_lowers_ripple_and_both_track() -> None:
    results = {}
    for com in ("simple", "balanced"):
        sc, e, c = run_srm([f"controller.commutator={com}"], f"srm-{com}")
        assert e.exit_reason == "finished" and c.exit_reason == "finished"
        tr = tracking(sc, e.trace)
        assert tr["speed_rms_error_rpm"] < sc.criteria.speed_rms_error_rpm
        assert tr["speed_final_error_rpm"] < sc.criteria.speed_final_error_rpm
        results[com] = torque_ripple(sc, e.trace)
    ratio = results["balanced"] / results["simple"]
    assert ratio < 0.85, results  # measured about 0.70 at positive torque


@pytest.mark.slow
def test_load_test_rides_through_the_random_load() -> None:
    sc, e, _ = run_srm([], "srm-load", "srm_load")
    t, w = e.trace["t"], e.trace["omega_m"] * 60 / (2 * math.pi)
    tr = tracking(sc, e.trace)
    assert tr["speed_final_error_rpm"] < sc.criteria.speed_final_error_rpm
    loaded = (t > 0.5) & (t < 0.75)
    assert e.trace["t_load"][loaded].mean() == pytest.approx(30.0, abs=3.0)
    assert (w[loaded] < 300).any(), "the load must actually pull the speed down"


ADAPTIVE = ["controller.model_error=0.2", "controller.commutator=balanced"]


@pytest.mark.slow
@pytest.mark.parametrize("commutator", ["simple", "balanced"])
@pytest.mark.parametrize("law", LAWS)
def test_every_adaptive_law_tracks_the_trapezoid(law: str, commutator: str) -> None:
    """On the full plant (harmonics the model lacks), from a 20 % wrong model."""
    sc, e, c = run_srm([*ADAPTIVE, f"controller.update_law={law}",
                        f"controller.commutator={commutator}"], f"srm-track-{law}-{commutator}")
    assert e.exit_reason == "finished" and c.exit_reason == "finished"
    tr = tracking(sc, e.trace)
    assert tr["speed_rms_error_rpm"] < sc.criteria.speed_rms_error_rpm, tr
    assert tr["speed_final_error_rpm"] < sc.criteria.speed_final_error_rpm, tr


def _weighted_distance(law: SrmAdaptive, p: np.ndarray, truth: np.ndarray) -> float:
    """|P - P_true| in the metric of the run's information matrix integral(xi xi' dt): the
    directions the experiment excited (the others no law can find)."""
    d = p - truth
    return float(np.sqrt(d @ law.info @ d))


@pytest.fixture(scope="module")
def matched_runs() -> dict[str, tuple[Any, SrmAdaptive, dict[str, Any]]]:
    """Each adaptive law on the plant that is the controller's model class (a2 = a3 = 0)."""
    runs = {}
    for law in LAWS:
        nodes: dict[str, Any] = {}
        sc, e, c = run_nodes("srm_trapezoid",
                             [*ADAPTIVE, f"controller.update_law={law}", "motor.srm.matched=true"],
                             f"srm-matched-{law}", nodes=nodes)
        assert e.exit_reason == "finished" and c.exit_reason == "finished"
        adaptive = nodes["controller"].stage.law
        assert isinstance(adaptive, SrmAdaptive)
        runs[law] = (sc, adaptive, report_estimates(sc, e.estimates_series, {}))
    return runs


@pytest.mark.slow
@pytest.mark.parametrize("law", LAWS)
def test_estimates_move_toward_the_true_vector_on_the_matched_plant(
        law: str, matched_runs: dict[str, tuple[Any, SrmAdaptive, dict[str, Any]]]) -> None:
    sc, adaptive, _ = matched_runs[law]
    truth = true_parameters(SrmModel.of(sc.plant_params()))
    start = _weighted_distance(adaptive, adaptive.p0, truth)
    end = _weighted_distance(adaptive, adaptive.p, truth)
    # measured (1.1 s trapezoid): least squares ~20x closer, gradient and Lyapunov ~4x,
    # normalized gradient ~2x
    assert end < start / 1.5, (start, end)


@pytest.mark.slow
@pytest.mark.parametrize("law", ["least_squares", "ls_forgetting"])
def test_least_squares_finds_the_machine_on_the_matched_plant(
        law: str, matched_runs: dict[str, tuple[Any, SrmAdaptive, dict[str, Any]]]) -> None:
    """The published estimates (from the bus): r, c0, c1, J start 20/20/10/20 % off."""
    _, _, est = matched_runs[law]
    for name in ("r", "c0", "c1", "J"):
        assert est[name]["rel_error"] < 0.5 * est[name]["initial_rel_error"], (name, est[name])


@pytest.mark.slow
def test_least_squares_converges_better_than_gradient(
        matched_runs: dict[str, tuple[Any, SrmAdaptive, dict[str, Any]]]) -> None:
    """Seed 000, section 4: "least squares converges better than gradient"."""
    def distance(law: str) -> float:
        sc, adaptive, _ = matched_runs[law]
        return _weighted_distance(adaptive, adaptive.p,
                                  true_parameters(SrmModel.of(sc.plant_params())))
    assert distance("least_squares") < 0.5 * distance("gradient")


def test_adaptive_run_plots_its_estimates(tmp_path: Any) -> None:
    """The SRM estimates plot (five parameters against the fundamental); a regression: the
    PMSM plot's signals were looked up for the SRM and the run ended in a KeyError."""
    from drive_hil.plots import write_plots

    sc, e, _ = run_srm([*ADAPTIVE, "controller.update_law=least_squares", "run.duration_s=0.2"],
                       "srm-plots")
    assert len(e.estimates_series.get("t", ())), "the estimates came over the bus"
    paths = write_plots(sc, e.trace, tmp_path, e.estimates_series)
    assert (tmp_path / "estimates.png") in paths
    assert (tmp_path / "estimates.png").stat().st_size > 10_000


# ---------------------------------------------------------------- the diodes inside the model


def test_a_stopped_srm_under_negative_voltage_stays_at_rest() -> None:
    """Issue 16: phases at zero current under -v_dc carry no current in any RK4 stage, so
    they make no torque: the rotor does not creep."""
    p = srm.SrmParams()
    for stepper in (srm.make_stepper(p, 1e-4, 2),
                    lambda x, u: srm.step(x, u, p, 1e-4, 2)):
        x: srm.State = (0.0, 0.0, 0.0, 0.0, 0.075)
        for _ in range(20000):
            x = stepper(x, (-200.0, -200.0, -200.0, 0.0))
        assert x[:3] == (0.0, 0.0, 0.0)
        assert abs(x[srm.OMEGA]) < 1e-12 and abs(x[srm.THETA] - 0.075) < 1e-9


def _run(stepper: Callable[..., srm.State], x: srm.State, u: tuple[float, ...],
         steps: int) -> srm.State:
    for _ in range(steps):
        x = stepper(x, u)
    return x


def test_rk4_keeps_fourth_order_where_the_clamp_acts() -> None:
    """Phase 1 conducts while phases 2 and 3 sit at zero under -200 V (the clamp acts in every
    stage): halving the step divides the error by about 16."""
    p = srm.SrmParams()
    x0: srm.State = (5.0, 0.0, 0.0, 20.0, 0.3)
    u = (60.0, -200.0, -200.0, 2.0)
    t_end = 4e-3
    ref = _run(srm.make_stepper(p, t_end / 2048, 1), x0, u, 2048)
    errors = []
    for n in (32, 64, 128):
        x = _run(srm.make_stepper(p, t_end / n, 1), x0, u, n)
        assert x[1] == x[2] == 0.0
        errors.append(max(abs(a - b) / max(abs(b), 1.0) for a, b in zip(x, ref, strict=True)))
    ratios = [errors[i] / errors[i + 1] for i in range(2)]
    assert all(12.0 < r < 20.0 for r in ratios), (errors, ratios)


def test_energy_balance_across_the_clamp() -> None:
    """Electrical input = copper loss + mechanical work (with friction) + change of the stored
    1/2 L i^2, integrated along a trajectory on which phase 1's current falls to zero and
    stays there (the diodes), within 1e-5 of the input energy."""
    p = srm.SrmParams()
    u = (-200.0, 80.0, -200.0, 3.0)
    dt, n = 2e-6, 2500  # 5 ms

    def f(y: tuple[float, ...]) -> tuple[float, ...]:
        x = y[:5]
        dx = srm.derivatives(x, u, p)  # type: ignore[arg-type]
        i = [v if v > 0.0 else 0.0 for v in x[:3]]  # what flows through the bridge
        p_in = sum(u[k] * i[k] for k in range(3))
        p_cu = sum(p.r * i[k] ** 2 for k in range(3))
        # the torque the plant itself integrates, from its own speed derivative
        t_e = p.j * dx[srm.OMEGA] + p.b * x[srm.OMEGA] + u[3]
        return (*dx, p_in, p_cu, t_e * x[srm.OMEGA])

    y: tuple[float, ...] = (20.0, 3.0, 0.0, 30.0, 0.2, 0.0, 0.0, 0.0)
    e_mag0 = srm.magnetic_coenergy_terms(y[:5], p)  # type: ignore[arg-type]
    clamped_at = None
    for step in range(n):
        k1 = f(y)
        k2 = f(tuple(a + 0.5 * dt * b for a, b in zip(y, k1, strict=True)))
        k3 = f(tuple(a + 0.5 * dt * b for a, b in zip(y, k2, strict=True)))
        k4 = f(tuple(a + dt * b for a, b in zip(y, k3, strict=True)))
        y = tuple(a + dt / 6 * (b1 + 2 * b2 + 2 * b3 + b4)
                  for a, b1, b2, b3, b4 in zip(y, k1, k2, k3, k4, strict=True))
        y = (*(max(v, 0.0) for v in y[:3]), *y[3:])
        if clamped_at is None and y[0] == 0.0:
            clamped_at = step
    assert clamped_at is not None and clamped_at < n // 2  # the clamp acted, early on
    e_in, e_cu, w_mech = y[5:]
    d_mag = srm.magnetic_coenergy_terms(y[:5], p) - e_mag0  # type: ignore[arg-type]
    assert e_in > 1.0
    assert abs(e_in - e_cu - w_mech - d_mag) < 1e-5 * e_in, (e_in, e_cu, w_mech, d_mag)


def test_a_current_reaching_zero_inside_a_step_matches_the_exact_solution() -> None:
    """Independent solution: rotor at theta = 0 (phase 1 unaligned, dL_1/dtheta = 0: no
    torque, the rotor stays put) with phase 1 demagnetized at -200 V. Then L_1 is constant and
    I_1(t) = -v/r + (I_0 + v/r) exp(-r t / L_1) down to its zero at t* = (L_1 / r)
    ln(1 + I_0 r / v), and 0 after (the diode). A step across t* ends exactly at 0 (a rule
    that held dI/dt at zero inside the RK4 stages left a positive current there); the steps
    before it follow the exponential; both steppers agree."""
    import math as m

    p = srm.SrmParams()
    v, i0 = 200.0, 12.0
    l1 = srm.inductance(srm.phase_angle(0.0, 0, p.n_r), p)
    t_star = l1 / p.r * m.log1p(i0 * p.r / v)
    x0: srm.State = (i0, 0.0, 0.0, 0.0, 0.0)
    u = (-v, -v, -v, 0.0)

    def exact(t: float) -> float:
        return max(0.0, -v / p.r + (i0 + v / p.r) * m.exp(-p.r * t / l1)) if t < t_star else 0.0

    errors = []
    # n steps to t*, then one step across it, t* at 0.4 or at 0.9 of that step
    for n, frac in ((8, 0.4), (16, 0.9), (32, 0.9), (32, 0.4)):
        dt = t_star / (n + frac)
        for stepper in (srm.make_stepper(p, dt, 1),
                        lambda x, uu, dt=dt: srm.step(x, uu, p, dt, 1)):
            x = x0
            for _ in range(n):
                x = stepper(x, u)
            errors.append(abs(x[0] - exact(n * dt)) / i0)
            x = stepper(x, u)
            assert x[0] == 0.0, x  # across the zero: exactly the diode's 0
            assert x[1] == x[2] == 0.0 and x[3] == 0.0  # no torque, no creep
    fast = errors[0::2]
    assert fast == pytest.approx(errors[1::2], rel=1e-9, abs=1e-15)  # the two steppers agree
    assert max(fast) < 1e-9, fast  # the exponential, to RK4's accuracy on it

