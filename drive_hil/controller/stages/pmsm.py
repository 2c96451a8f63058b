"""The PMSM control stage (seed 001): Park transforms, input-output linearization and the
MRAS load-torque and flux/resistance estimators, each switched on by the scenario."""

from __future__ import annotations

import dataclasses
import math

from drive_hil.config import Scenario
from drive_hil.controller.laws.pmsm_iol import IolGains, PmsmIolLaw
from drive_hil.controller.laws.pmsm_mras import (
    FluxResistanceEstimator,
    MrasGains,
    MrasLoadEstimator,
    ObserverGains,
    error_matrix,
)
from drive_hil.controller.laws.pmsm_sampled import CurrentMap, current_map
from drive_hil.models.pmsm import ESTIMATE_SETS, PmsmControllerSettings
from drive_hil.models.transforms import abc_to_dq, dq_to_abc
from drive_hil.references import SpeedReference


def _gains(cls: type, values: dict[str, float | None]) -> object:
    """A gains dataclass with the scenario's values where given, its own defaults elsewhere."""
    return cls(**{k: v for k, v in values.items() if v is not None})


class PmsmStage:
    estimate_sets = ESTIMATE_SETS

    def __init__(self, sc: Scenario) -> None:
        c: PmsmControllerSettings = sc.controller.settings
        est = c.estimate
        self.model = sc.controller_model()
        self.dt = dt = sc.run.control_period_s
        self.law = PmsmIolLaw(
            self.model,
            IolGains(k_w1=c.k_w1, k_w2=c.k_w2, k_w0=c.k_w0, k_id=c.k_id, k_id0=c.k_id0),
            v_max=sc.plant.v_dc / math.sqrt(3.0),
            dt=dt,
        )
        self.reference = SpeedReference(sc.reference)
        self.i_d_ref = sc.reference.i_d_a
        advance = sc.controller.angle_advance_periods
        if advance is None:  # a command acts at once in lockstep, a period later in real time
            advance = 1.5 if sc.run.mode == "realtime" else 0.5
        self.advance = advance * dt
        # the sampled plant (pmsm_sampled): a command acts `delay` periods after its sample,
        # and lies where it was computed at `aligned_at` of the period it is held over
        self.sampled = c.discretization == "sampled"
        self.delay = 1 if sc.run.mode == "realtime" else 0
        self.aligned_at = advance - self.delay
        self.r0 = est.r_s0 if est.r_s0 is not None else self.model.r_s
        self.psi0 = est.psi_m0 if est.psi_m0 is not None else self.model.psi_m
        mras = _gains(MrasGains, {"k_tp": est.k_tp, "k_ti": est.k_ti})
        observer = _gains(ObserverGains, {f.name: getattr(est, f.name)
                                          for f in dataclasses.fields(ObserverGains)})
        self.load_est = (
            MrasLoadEstimator(error_matrix(c.k_w1, c.k_w2, c.k_id), self.model.n_p,
                              self.model.j, mras, est.t_load0)  # type: ignore[arg-type]
            if est.load else None
        )
        self.flux_res = (
            FluxResistanceEstimator(self.model.l_d, self.model.l_q, observer,  # type: ignore[arg-type]
                                    self.r0, self.psi0, est.flux, est.resistance)
            if est.flux or est.resistance else None
        )
        self.publishes = self.load_est is not None or self.flux_res is not None
        self.reset()

    def reset(self) -> None:
        self.law.reset()
        self.law.set_estimates(self.r0, self.psi0)
        for e in (self.load_est, self.flux_res):
            if e is not None:
                e.reset()
        self.t_load_hat = self.load_est.value if self.load_est else 0.0
        self.dt_load_hat = 0.0
        self.r_hat, self.psi_hat = self.r0, self.psi0
        self.v_held = (0.0, 0.0)  # real time, sampled: the command held over this period
        self.omega_prev: float | None = None  # sampled: the last sample's speed

    def step(self, k: int, theta_m: float, omega_m: float,
             currents: tuple[float, float, float]) -> tuple[float, float, float]:
        if self.sampled:
            return self._sampled_step(k, theta_m, omega_m, currents)
        n_p, dt, law = self.model.n_p, self.dt, self.law
        theta_e = n_p * theta_m
        omega_e = n_p * omega_m
        i_d, i_q = abc_to_dq(currents[0], currents[1], currents[2], theta_e)
        w, dw, ddw = self.reference(k * dt)
        v_d, v_q = law.update(omega_e, i_d, i_q, (n_p * w, n_p * dw, n_p * ddw), self.i_d_ref,
                              self.t_load_hat, self.dt_load_hat)
        if self.load_est is not None:
            self.t_load_hat = self.load_est.update(*law.model_error, dt)
            self.dt_load_hat = self.load_est.rate
        if self.flux_res is not None:
            self.r_hat, self.psi_hat = self.flux_res.update(i_q, i_d, v_q, v_d, omega_e, dt)
            law.set_estimates(self.r_hat, self.psi_hat)
        return dq_to_abc(v_d, v_q, theta_e + omega_e * self.advance)

    def _sampled_step(self, k: int, theta_m: float, omega_m: float,
                      currents: tuple[float, float, float]) -> tuple[float, float, float]:
        """The law and the observer on the sampled plant's current map. In real time the
        command answers the next sample: the law runs on the currents predicted there
        from the command the plant holds now, and the observer is fed that held one."""
        n_p, dt, law = self.model.n_p, self.dt, self.law
        theta_e = n_p * theta_m
        omega_e = n_p * omega_m
        i_d, i_q = abc_to_dq(currents[0], currents[1], currents[2], theta_e)
        # each period's map at its mid-period speed: at 1 ms a fast start changes the speed,
        # and with it the back-EMF, by a volt or so within the period. The acceleration is
        # the measured one (the model's would carry the load estimate's error into the
        # speed the law sees, and hide that error from it)
        a0 = 0.0 if self.omega_prev is None else (omega_e - self.omega_prev) / dt
        self.omega_prev = omega_e
        cm = self._map(omega_e + 0.5 * dt * a0)
        if self.delay:  # the state at the next sample: currents on the map, speed by trapezoid
            at = k + 1
            i_d_law, i_q_law = cm.apply(i_d, i_q, *self.v_held)
            # the next period's acceleration: this one's, moved by the torque's change
            a1 = a0 + (law.acceleration(omega_e, i_d_law, i_q_law, 0.0)[1]
                       - law.acceleration(omega_e, i_d, i_q, 0.0)[1])
            omega_law = omega_e + 0.5 * dt * (a0 + a1)
            cm_law = self._map(omega_law + 0.5 * dt * a1)
        else:
            at, omega_law, i_d_law, i_q_law, cm_law = k, omega_e, i_d, i_q, cm
        w, dw, ddw = self.reference(at * dt)
        v_d, v_q = law.update(omega_law, i_d_law, i_q_law, (n_p * w, n_p * dw, n_p * ddw),
                              self.i_d_ref, self.t_load_hat, self.dt_load_hat, cm_law)
        held = self.v_held if self.delay else (v_d, v_q)
        self.v_held = (v_d, v_q)
        if self.load_est is not None:
            self.t_load_hat = self.load_est.update(*law.model_error, dt)
            self.dt_load_hat = self.load_est.rate
        if self.flux_res is not None:
            self.r_hat, self.psi_hat = self.flux_res.update(i_q, i_d, held[1], held[0],
                                                            omega_e, dt, cm)
            law.set_estimates(self.r_hat, self.psi_hat)
        return dq_to_abc(v_d, v_q, theta_e + omega_e * self.advance)

    def _map(self, omega_e: float) -> CurrentMap:
        m, law = self.model, self.law
        return current_map(omega_e, law.r_s, law.psi_m, m.l_d, m.l_q, self.dt, self.aligned_at)

    def estimates(self) -> dict[str, float]:
        return {"R_s_hat": self.r_hat, "Psi_m_hat": self.psi_hat, "T_L_hat": self.t_load_hat}

    def estimator_resets(self) -> int:
        return ((self.load_est.diverged if self.load_est else 0)
                + (self.flux_res.diverged if self.flux_res else 0))
