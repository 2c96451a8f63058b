"""Seed 001's estimators: the Lyapunov solution, the error dynamics, and closed-loop
convergence over CAN from several starts, with and without the estimators."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from drive_hil.config import Scenario
from drive_hil.controller.laws.pmsm_mras import (
    FluxResistanceEstimator,
    ObserverGains,
    error_matrix,
    lyapunov_p,
)
from drive_hil.controller.stages.pmsm import PmsmStage
from drive_hil.report import estimates, tracking
from drive_hil.scenario import load_scenario

from .helpers import run_nodes


@pytest.mark.parametrize("gains", [(1e4, 140.0, 1000.0), (2500.0, 70.0, 300.0)])
def test_lyapunov_solution_satisfies_its_equation(gains: tuple[float, float, float]) -> None:
    a_m = error_matrix(*gains)
    q = np.diag([1.0, 2.0, 3.0])
    p = lyapunov_p(a_m, q)
    assert np.allclose(a_m.T @ p + p @ a_m, -q, atol=1e-9 * np.abs(p).max())
    assert np.allclose(p, p.T)
    assert np.all(np.linalg.eigvalsh(p) > 0)


def test_lyapunov_solution_of_the_seed_matrix_is_its_closed_form() -> None:
    # A_M = [[0, 1], [-a, -b]] (+) [-k]: with Q = I, A' P + P A = -I solves by hand to
    # p11 = (a^2 + a + b^2) / (2ab), p12 = 1 / (2a), p22 = (1 + a) / (2ab), p33 = 1 / (2k)
    a, b, k = 1e4, 140.0, 1000.0
    p = lyapunov_p(error_matrix(a, b, k))
    want = np.array([[(a * a + a + b * b) / (2 * a * b), 1 / (2 * a), 0.0],
                     [1 / (2 * a), (1 + a) / (2 * a * b), 0.0],
                     [0.0, 0.0, 1 / (2 * k)]])
    assert np.allclose(p, want, rtol=1e-12, atol=0.0)
    assert (p == p.T).all()


def _load_error_poles(sc: Scenario) -> np.ndarray:
    """Poles of (y~1, y~2, integral of the load estimate) under the scenario's gains:
    y~1' = y~2 - c dT,  y~2' = -k_w1 y~1 - k_w2 y~2,  T_hat = I + k_tp s, I' = k_ti s,
    s = (P b)_1 y~1 + (P b)_2 y~2, c = n_p/j."""
    c_ = sc.controller.settings
    m = sc.controller_model()
    load_est = PmsmStage(sc).load_est
    assert load_est is not None
    est = load_est.gains  # the scenario's gains, or the law's defaults where it gives none
    p = lyapunov_p(error_matrix(c_.k_w1, c_.k_w2, c_.k_id))
    c = m.n_p / m.j
    pb = p @ np.array([-c, 0.0, 0.0])
    mat = np.array([
        [c * est.k_tp * pb[0], 1.0 + c * est.k_tp * pb[1], c],
        [-c_.k_w1, -c_.k_w2, 0.0],
        [est.k_ti * pb[0], est.k_ti * pb[1], 0.0],
    ])
    return np.linalg.eigvals(mat)


def test_seed_gains_make_the_load_error_dynamics_fast_and_damped() -> None:
    sc = load_scenario("scenarios/pmsm_seed.toml")
    poles = _load_error_poles(sc)
    assert poles.real.max() < -100.0
    # damping ratio of every complex pair above 0.5
    zeta = -poles.real / np.abs(poles)
    assert zeta.min() > 0.5
    # the paper's integral-only law with a small gain would ring: the test can tell
    ringing = _load_error_poles(load_scenario("scenarios/pmsm_seed.toml",
                                              ["controller.estimate.k_tp=0",
                                               "controller.estimate.k_ti=1e-4"]))
    assert (-ringing.real / np.abs(ringing)).min() < 0.1


def test_observer_converges_on_an_exact_current_model() -> None:
    """Without the bus: feed the estimator an exact rotor-frame current model."""
    r, psi, l_d, l_q = 1.07, 0.2, 2.3e-3, 4.6e-3
    est = FluxResistanceEstimator(l_d, l_q, ObserverGains(), r0=0.6 * r, psi0=1.4 * psi)
    dt, omega = 1e-4, 250.0
    i_q, i_d = 0.8, 1.0
    for k in range(20_000):
        # currents held by voltages that keep them constant on the true plant
        v_q = r * i_q + omega * (l_d * i_d + psi) + 0.5 * np.sin(k * dt * 60)
        v_d = r * i_d - omega * l_q * i_q
        r_hat, psi_hat = est.update(i_q, i_d, v_q, v_d, omega, dt)
        i_q += dt * (v_q - r * i_q - omega * (l_d * i_d + psi)) / l_q
    assert r_hat == pytest.approx(r, rel=0.01)
    assert psi_hat == pytest.approx(psi, rel=0.01)


def run_over_can(overrides: list[str], channel: str) -> tuple[Scenario, Any, Any]:
    return run_nodes("pmsm_seed", overrides, channel)


@pytest.mark.parametrize("ratio", [0.5, 0.8, 1.5])
def test_estimates_converge_from_several_starts(ratio: float) -> None:
    sc, e, c = run_over_can([f"controller.estimate.r_s0={1.07 * ratio}",
                             f"controller.estimate.psi_m0={0.2 * ratio}",
                             "run.duration_s=0.6"], f"ad-{ratio}")
    assert e.exit_reason == "finished" and c.exit_reason == "finished"
    est = estimates(sc, e.estimates_series, e.trace)
    assert set(est) == {"R_s", "psi_m", "T_L"}
    for name, v in est.items():
        assert v["rel_error"] < 0.02, (name, v)
    tr = tracking(sc, e.trace)
    assert tr["speed_final_error_rpm"] < 1.0
    assert tr["i_d_final_error_a"] < 0.05


def test_estimators_off_leave_the_steady_error_they_remove() -> None:
    off = ["controller.estimate.load=false", "controller.estimate.flux=false",
           "controller.estimate.resistance=false"]
    sc_off, e_off, _ = run_over_can(off, "ad-off")
    sc_on, e_on, _ = run_over_can([], "ad-on")
    err_off = tracking(sc_off, e_off.trace)["speed_final_error_rpm"]
    err_on = tracking(sc_on, e_on.trace)["speed_final_error_rpm"]
    # off: the 1 N m load and the 80 % model leave a large steady error (about 100 rpm)
    assert err_off > 50.0
    assert err_on < 1.0
    assert e_off.estimates_series == {}  # nothing estimated, nothing published


def test_each_estimator_switches_off_on_its_own() -> None:
    # flux and resistance known exactly, only the load estimated
    sc, e, _ = run_over_can(["controller.estimate.flux=false",
                             "controller.estimate.resistance=false",
                             "controller.estimate.r_s0=1.07", "controller.estimate.psi_m0=0.2"],
                            "ad-load")
    est = estimates(sc, e.estimates_series, e.trace)
    assert set(est) == {"T_L"} and est["T_L"]["rel_error"] < 0.02
    r_hat = np.asarray(e.estimates_series["R_s_hat"])
    assert np.all(r_hat == pytest.approx(1.07, abs=1e-4))  # held at its initial value
