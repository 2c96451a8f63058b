"""The SRM control stage (seed 000): the commutator and feedback-linearizing control with
known parameters, or the adaptive control of sections 3.5-3.6 with one of its update laws."""

from __future__ import annotations

from drive_hil.config import Scenario
from drive_hil.controller.laws.srm import SrmControl, SrmGains
from drive_hil.controller.laws.srm_adaptive import AdaptiveGains, SrmAdaptive
from drive_hil.models.srm import ESTIMATE_SETS, SrmControllerSettings, SrmModel
from drive_hil.references import SpeedReference

#: adaptation gains per SRM update law (relative rates, measured in docs/srm.md)
DEFAULT_GAIN = {"lyapunov": 1e-6, "gradient": 2.0, "normalized_gradient": 1e4,
                "least_squares": 1e5, "ls_forgetting": 1e5}


class SrmStage:
    def __init__(self, sc: Scenario) -> None:
        c: SrmControllerSettings = sc.controller.settings
        self.dt = dt = sc.run.control_period_s
        # the controller knows the fundamental of the inductance (section 3.2), off by
        # controller.model_error where the adaptive laws are to find it
        model = SrmModel.of(sc.plant_params()).perturbed(c.model_error)
        self.law: SrmControl | SrmAdaptive
        if c.update_law == "known":
            self.law = SrmControl(model, SrmGains(c.k_i, c.lambda_p, c.lambda_w, c.i_max),
                                  c.commutator, c.overlap_deg, v_max=sc.plant.v_dc, dt=dt)
        else:
            gain = c.adapt_gain if c.adapt_gain is not None else DEFAULT_GAIN[c.update_law]
            self.law = SrmAdaptive(
                model, c.update_law,
                AdaptiveGains(k_a=c.lambda_p + c.lambda_w, k_w=c.lambda_p * c.lambda_w,
                              k_e0=c.k_e0, gamma=gain, forgetting=c.forgetting, k_i=c.k_i,
                              i_max=c.i_max),
                c.commutator, c.overlap_deg, v_max=sc.plant.v_dc, dt=dt)
        self.publishes = isinstance(self.law, SrmAdaptive)
        self.estimate_sets = ESTIMATE_SETS if self.publishes else {}
        self.reference = SpeedReference(sc.reference)
        advance = sc.controller.angle_advance_periods
        if advance is None:  # a command acts at once in lockstep, a period later in real time
            advance = 1.5 if sc.run.mode == "realtime" else 0.5
        self.advance = advance * dt

    def reset(self) -> None:
        self.law.reset()

    def step(self, k: int, theta_m: float, omega_m: float,
             currents: tuple[float, float, float]) -> tuple[float, float, float]:
        return self.law.update(theta_m + omega_m * self.advance, omega_m, currents,
                               self.reference(k * self.dt))

    def estimates(self) -> dict[str, float]:
        if not isinstance(self.law, SrmAdaptive):
            return {}
        e = self.law.estimates
        return {"R_hat": e["r"], "C0_hat": e["c0"], "C1_hat": e["c1"], "J_hat": e["J"],
                "B_hat": e["B"]}

    def estimator_resets(self) -> int:
        return 0
