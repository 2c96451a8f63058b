"""The PMSM (seed 001) behind a two-level bridge, as the emulator node drives it."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

from drive_hil.config import Scenario
from drive_hil.emulator.adapters import PHASE_ANGLE
from drive_hil.emulator.inverter import limit_star_voltage, star_error
from drive_hil.emulator.load import passive_load
from drive_hil.emulator.plant import pmsm, pmsm_open
from drive_hil.emulator.plant.mechanics import make_passive_stepper
from drive_hil.models.pmsm import DRIFTABLE, ESTIMATE_SETS
from drive_hil.models.transforms import dq_to_abc, inverse_park, park
from drive_hil.units import RPM

SQRT3_2 = 0.8660254037844386
#: the input that marks the open bridge (all six switches off) for the stepper
OPEN = (math.nan, math.nan)


class PmsmAdapter:
    """PMSM behind a two-level bridge: commands become a stationary-frame voltage vector
    limited to v_dc / sqrt(3). Outputs off is every switch open
    (:mod:`drive_hil.emulator.plant.pmsm_open`: the freewheeling diodes) or, with
    ``plant.safe_state = "short"``, the zero voltage vector (the active short circuit)."""

    trace_names: tuple[str, ...] = ("t", *pmsm.STATE_NAMES, "t_e", "t_load", "u_d", "u_q")
    estimate_sets = ESTIMATE_SETS

    def __init__(self, sc: Scenario) -> None:
        self.sc = sc
        self.base = sc.plant_params()
        self.params = self.base
        self.v_dc = sc.plant.v_dc
        #: the last period's largest |phase current| [A] and |speed| [rad/s] at its
        #: substeps' ends (the node's trips look inside the period)
        self.peak = [0.0, 0.0]

    def initial(self) -> tuple[float, ...]:
        return (0.0, 0.0, self.sc.plant.initial_speed_rpm * RPM, 0.0)

    def stepper(self) -> Callable[..., Any]:
        """One control period in ``plant.substeps`` substeps; :attr:`peak` gets the
        period's largest |phase current| and |speed| at the substeps' ends (the trips)."""
        dt, n = self.sc.run.control_period_s, self.sc.plant.substeps
        load = passive_load(self.sc.load)
        one: Callable[..., Any] = (pmsm.make_stepper(self.params, dt / n, 1) if load is None
               else make_passive_stepper(pmsm.derivatives, self.params, pmsm.OMEGA_M,
                                         pmsm.THETA_M, load, dt / n, 1))
        if not self.sc.inverter.ideal:
            one = self._switching(one)
        peak, n_p, rng = self.peak, self.params.n_p, range(n)
        diodes = (pmsm_open.make_open_stepper(self.params, self.v_dc, dt, n, load, peak)
                  if self.sc.plant.safe_state == "open" else None)

        def step(x: tuple[float, ...], u: tuple[float, float, float]) -> Any:
            if u[0] != u[0]:  # NaN: the open bridge
                assert diodes is not None
                return diodes(x, u[2])
            i_peak = w_peak = 0.0
            for _ in rng:
                x = one(x, u)
                ia, ib, ic = dq_to_abc(x[0], x[1], n_p * x[3])
                i_peak = max(i_peak, abs(ia), abs(ib), abs(ic))
                w_peak = max(w_peak, abs(x[2]))
            peak[0], peak[1] = i_peak, w_peak
            return x

        return step

    def _switching(self, one: Callable[..., Any]) -> Callable[..., Any]:
        """A substep of the bridge with dead time and device drops: ``one`` with the error
        voltage of the phase currents' signs at its start (averaged over the PWM period)."""
        inv, v_dc, p = self.sc.inverter, self.v_dc, self.params
        dead_v = inv.dead_time_s * inv.pwm_hz * v_dc

        def step(x: tuple[float, ...], u: tuple[float, float, float]) -> tuple[float, ...]:
            ua, ub, tl = u
            u_abc = (ua, -0.5 * ua + SQRT3_2 * ub, -0.5 * ua - SQRT3_2 * ub)
            i_abc = dq_to_abc(x[pmsm.I_D], x[pmsm.I_Q], p.n_p * x[pmsm.THETA_M])
            ea, eb = star_error(i_abc, u_abc, v_dc, dead_v, inv.v_switch_drop,
                                inv.v_diode_drop)
            return one(x, (ua + ea, ub + eb, tl))

        return step

    def angle_speed(self, x: tuple[float, ...]) -> tuple[float, float]:
        return x[pmsm.THETA_M], x[pmsm.OMEGA_M]

    def phase_currents(self, x: tuple[float, ...]) -> tuple[float, float, float]:
        return dq_to_abc(x[pmsm.I_D], x[pmsm.I_Q], self.params.n_p * x[pmsm.THETA_M])

    def command(self, u_a: float, u_b: float, u_c: float) -> tuple[tuple[float, ...], bool]:
        ua, ub, sat = limit_star_voltage(u_a, u_b, u_c, self.v_dc)
        return (ua, ub), sat

    def outputs_off(self) -> tuple[float, ...]:
        return OPEN if self.sc.plant.safe_state == "open" else (0.0, 0.0)

    def full_input(self, u: tuple[float, ...], t_load: float) -> tuple[float, ...]:
        return (u[0], u[1], t_load)

    def trace_row(self, t: float, x: tuple[float, ...], u: tuple[float, ...],
                  t_load: float) -> tuple[float, ...]:
        p = self.params
        if u[0] != u[0]:  # the open bridge: the voltage its diodes apply at this instant
            u_d, u_q = pmsm_open.open_voltage(p, self.v_dc, x, t_load)  # type: ignore[arg-type]
            return (t, *x, pmsm.torque(x[0], x[1], p), t_load, u_d, u_q)
        th = p.n_p * x[pmsm.THETA_M]
        c, s = math.cos(th), math.sin(th)
        return (t, *x, pmsm.torque(x[0], x[1], p), t_load, u[0] * c + u[1] * s,
                -u[0] * s + u[1] * c)

    def open_phase(self, x: tuple[float, ...], phase: str) -> tuple[float, ...]:
        # the current along the open phase's axis is forced to zero (stiff open winding)
        th = self.params.n_p * x[pmsm.THETA_M]
        ia, ib = inverse_park(x[pmsm.I_D], x[pmsm.I_Q], th)
        ang = PHASE_ANGLE[phase]
        ux, uy = math.cos(ang), math.sin(ang)
        dot = ia * ux + ib * uy
        d, q = park(ia - dot * ux, ib - dot * uy, th)
        return (d, q, x[2], x[3])

    def drift(self, parameter: str, factor: float) -> None:
        name = DRIFTABLE[parameter]  # the scenario refused any other
        self.params = dataclasses.replace(self.params, **{name: getattr(self.base, name) * factor})
