"""Seed 001's law and observer on the sampled plant (controller.discretization = "sampled"):
the one-period current map against the plant's own integrator, the law's mean rates, the
observer's bias at 1 ms, and the seed's experiment at 1 kHz in lockstep and with the real
time's one period of delay, without a bus (the plant stepped here, the command held)."""

from __future__ import annotations

import dataclasses
import math

import pytest

from drive_hil.controller.laws.pmsm_iol import IolGains, PmsmIolLaw
from drive_hil.controller.laws.pmsm_mras import FluxResistanceEstimator, ObserverGains
from drive_hil.controller.laws.pmsm_sampled import current_map
from drive_hil.controller.stages.pmsm import PmsmStage
from drive_hil.emulator.plant import pmsm as plant
from drive_hil.models.pmsm import PmsmParams
from drive_hil.models.transforms import clarke, dq_to_abc, inverse_park
from drive_hil.scenario import load_scenario

#: the seed's machine with its speed held (a rotor of huge inertia, no friction)
HELD = dataclasses.replace(PmsmParams(), j=1e12, b=0.0)


def _plant_period(p: PmsmParams, i_d: float, i_q: float, omega_m: float, v_d: float,
                  v_q: float, dt: float, substeps: int,
                  theta_m: float = 0.3) -> tuple[float, float]:
    """One period of the emulator's plant: the rotor-frame command put into the stator frame
    at the middle of the period (the controller's half-period advance) and held there."""
    alpha, beta = inverse_park(v_d, v_q, p.n_p * (theta_m + omega_m * 0.5 * dt))
    x = plant.step((i_d, i_q, omega_m, theta_m), (alpha, beta, 0.0), p, dt, substeps)
    return x[0], x[1]


CASES = [(1.0, 0.8, 62.83, -1.0, 50.0), (0.0, 0.0, 62.83, 0.0, 0.0),
         (2.0, -1.0, -150.0, 10.0, -30.0), (-3.0, 5.0, 10.0, 80.0, -20.0)]


@pytest.mark.parametrize("dt", [1e-4, 1e-3])
@pytest.mark.parametrize(("i_d", "i_q", "omega_m", "v_d", "v_q"), CASES)
def test_the_current_map_is_the_plant_over_one_period(dt: float, i_d: float, i_q: float,
                                                      omega_m: float, v_d: float,
                                                      v_q: float) -> None:
    """Two RK4 steps of the map are the plant's two RK4 substeps (the same method, written
    apart: the map in the rotor frame with the held vector turning, the plant in the stator
    frame with the Park rotation inside); with 16 steps it meets the plant's converged
    solution (256 substeps) within 1e-6 A."""
    p = HELD
    w = p.n_p * omega_m
    got = current_map(w, p.r_s, p.psi_m, p.l_d, p.l_q, dt).apply(i_d, i_q, v_d, v_q)
    want = _plant_period(p, i_d, i_q, omega_m, v_d, v_q, dt, 2)
    assert got == pytest.approx(want, rel=1e-12, abs=1e-12)
    fine = current_map(w, p.r_s, p.psi_m, p.l_d, p.l_q, dt, steps=16)
    assert fine.apply(i_d, i_q, v_d, v_q) == pytest.approx(
        _plant_period(p, i_d, i_q, omega_m, v_d, v_q, dt, 256), abs=1e-6)


def test_the_sampled_law_makes_the_mean_rates_what_the_outer_law_asks() -> None:
    """On the map, the command moves i_d by dt * u2 exactly and y2 by dt * u1 up to the
    reluctance term's product of two changes; the continuous law's command misses both."""
    m, dt = PmsmParams(), 1e-3
    w, i_d, i_q, w_ref = 4 * 47.77, 1.17, 1.7, (251.3, 0.0, 0.0)
    cm = current_map(w, m.r_s, m.psi_m, m.l_d, m.l_q, dt)
    misses = []
    for sampled in (True, False):
        law = PmsmIolLaw(m, IolGains(k_id=300.0), 173.0, dt)
        v = law.update(w, i_d, i_q, w_ref, 1.0, 0.0, 0.0, cm if sampled else None)
        y2 = law.y2
        u1 = -law.gains.k_w1 * (w - w_ref[0]) - law.gains.k_w2 * y2
        u2 = -law.gains.k_id * (i_d - 1.0)
        nd, nq = cm.apply(i_d, i_q, *v)
        y2_next = law.acceleration(w, nd, nq, 0.0)[1]
        if sampled:
            assert (nd - i_d) / dt == pytest.approx(u2, rel=1e-9)
            assert (y2_next - y2) / dt == pytest.approx(u1, rel=2e-3)
        else:
            misses.append(abs((y2_next - y2) / dt - u1) / abs(u1))
    assert misses[0] > 0.1  # the test can tell the two apart


@pytest.mark.parametrize(("map_it", "worst"), [(True, 0.005), (False, None)])
def test_the_sampled_observer_has_no_bias_at_1_ms(map_it: bool, worst: float | None) -> None:
    """The emulator's plant at 600 rpm, 1 ms, the voltage of the steady state held in the
    stator frame with a small q ripple to excite the estimator: on the map, R_s and psi_m
    converge within 0.5 %; Euler's observer (eq. 18 as written) leaves R_s 10 % or more
    off, the bias that grows as the period squared."""
    p, dt = HELD, 1e-3
    omega_m, theta = 62.83, 0.0
    w = p.n_p * omega_m
    est = FluxResistanceEstimator(p.l_d, p.l_q, ObserverGains(), r0=0.8 * p.r_s,
                                  psi0=0.8 * p.psi_m)
    cm = None
    i_d, i_q = 1.0, 0.8
    for k in range(20_000):
        v_d = p.r_s * 1.0 - w * p.l_q * 0.8
        v_q = p.r_s * 0.8 + w * (p.l_d * 1.0 + p.psi_m) + 2.0 * math.sin(k * dt * 40.0)
        if map_it:
            cm = current_map(w, est.r_hat, est.psi_hat, p.l_d, p.l_q, dt)
        r_hat, psi_hat = est.update(i_q, i_d, v_q, v_d, w, dt, cm if map_it else None)
        i_d, i_q = _plant_period(p, i_d, i_q, omega_m, v_d, v_q, dt, 8, theta)
        theta += omega_m * dt
    if worst is not None:
        assert r_hat == pytest.approx(p.r_s, rel=worst)
        assert psi_hat == pytest.approx(p.psi_m, rel=worst)
    else:
        assert abs(r_hat / p.r_s - 1.0) > 0.1


def _closed_loop(sets: list[str]) -> tuple[PmsmStage, float]:
    """pmsm_seed's experiment with ``sets``, the plant (8 substeps) stepped here; in real time
    each command is held over the period after the one it answers. Returns the stage and the
    largest phase current."""
    sc = load_scenario("pmsm_seed", sets)
    stage, p, dt = PmsmStage(sc), sc.plant_params(), sc.run.control_period_s
    x, held, peak = (0.0, 0.0, 0.0, 0.0), (0.0, 0.0), 0.0
    for k in range(round(sc.run.duration_s / dt)):
        t_load = 1.0 if k * dt >= 0.1 else 0.0
        cmd = clarke(*stage.step(k, x[3], x[2], dq_to_abc(x[0], x[1], p.n_p * x[3])))
        u, held = (held, cmd) if sc.run.mode == "realtime" else (cmd, cmd)
        x = plant.step(x, (u[0], u[1], t_load), p, dt, 8)
        peak = max(peak, math.hypot(x[0], x[1]))
        if not peak < 100.0:
            break
    return stage, peak


AT_1KHZ = ["run.control_period_s=1e-3", "controller.estimate.k_tp=2e-7",
           "controller.estimate.k_ti=2e-5"]


@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_seed_001_at_1_khz_on_the_sampled_plant(mode: str) -> None:
    """The seed's gains at 1 ms: "sampled" reproduces its estimates within 1 % in both modes
    (real time: a period of delay, predicted); the paper's continuous-time forms leave R_s
    47 % low (measured), the observer's bias."""
    stage, peak = _closed_loop([*AT_1KHZ, f'run.mode="{mode}"',
                                'controller.discretization="sampled"'])
    assert peak < 30.0
    assert stage.r_hat == pytest.approx(1.07, rel=0.01)
    assert stage.psi_hat == pytest.approx(0.2, rel=0.01)
    assert stage.t_load_hat == pytest.approx(1.0, rel=0.01)
    continuous, _ = _closed_loop([*AT_1KHZ, f'run.mode="{mode}"'])
    assert continuous.r_hat < 0.9 * 1.07


def test_sampled_at_the_papers_period_keeps_the_seeds_estimates() -> None:
    """At 0.1 ms the two forms agree in the end; the sampled one's R_s bias is smaller."""
    sampled, _ = _closed_loop(['controller.discretization="sampled"'])
    continuous, _ = _closed_loop([])
    for stage in (sampled, continuous):
        assert stage.t_load_hat == pytest.approx(1.0, rel=0.02)
        assert stage.psi_hat == pytest.approx(0.2, rel=0.02)
    assert abs(sampled.r_hat / 1.07 - 1) < abs(continuous.r_hat / 1.07 - 1)
