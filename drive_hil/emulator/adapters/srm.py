"""The SRM (seed 000) behind three asymmetric half bridges, as the emulator node drives it."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

from drive_hil.config import Scenario
from drive_hil.emulator.adapters import PHASE_INDEX
from drive_hil.emulator.inverter import asymmetric_error
from drive_hil.emulator.load import passive_load
from drive_hil.emulator.plant import srm
from drive_hil.emulator.plant.mechanics import make_passive_stepper
from drive_hil.models.srm import DRIFTABLE, ESTIMATE_SETS
from drive_hil.units import RPM


def _diodes(x: list[float]) -> None:
    """The asymmetric bridges' diodes at a substep's end: no current below zero."""
    for k in range(3):
        if x[k] < 0.0:
            x[k] = 0.0


class SrmAdapter:
    """SRM behind three asymmetric half bridges: each phase voltage limited to +-v_dc, the
    current clamped at zero by the diodes; outputs off is every switch open, so a phase that
    still carries current sees -v_dc through its diodes until the current is zero."""

    trace_names: tuple[str, ...] = ("t", *srm.STATE_NAMES, "t_e", "t_load", "u_1", "u_2", "u_3")
    estimate_sets = ESTIMATE_SETS

    def __init__(self, sc: Scenario) -> None:
        self.sc = sc
        self.base = sc.plant_params()
        self.params = self.base
        self.v_dc = sc.plant.v_dc
        self.open: set[int] = set()
        #: the last period's largest phase current [A] and |speed| [rad/s] at its substeps'
        #: ends (the node's trips look inside the period)
        self.peak = [0.0, 0.0]

    def initial(self) -> tuple[float, ...]:
        return (0.0, 0.0, 0.0, self.sc.plant.initial_speed_rpm * RPM, 0.0)

    def stepper(self) -> Callable[..., Any]:
        """One control period in ``plant.substeps`` substeps; :attr:`peak` gets the
        period's largest phase current and |speed| at the substeps' ends (the trips)."""
        dt, n = self.sc.run.control_period_s, self.sc.plant.substeps
        inv = self.sc.inverter
        load = passive_load(self.sc.load)
        one: Callable[..., Any] = (srm.make_stepper(self.params, dt / n, 1) if load is None
               else make_passive_stepper(srm.derivatives, self.params, srm.OMEGA, srm.THETA,
                                         load, dt / n, 1, post=_diodes))
        ideal = inv.ideal
        v_dc, v_sw, v_d = self.v_dc, inv.v_switch_drop, inv.v_diode_drop
        peak, rng = self.peak, range(n)

        def step(x: tuple[float, ...], u: tuple[float, ...]) -> tuple[float, ...]:
            u1, u2, u3, tl = u
            i_peak = w_peak = 0.0
            for _ in rng:
                if ideal:
                    x = one(x, u)
                else:  # device drops, averaged over the PWM period, by the current's sign
                    x = one(x, (u1 + asymmetric_error(x[0], u1, v_dc, v_sw, v_d),
                                u2 + asymmetric_error(x[1], u2, v_dc, v_sw, v_d),
                                u3 + asymmetric_error(x[2], u3, v_dc, v_sw, v_d), tl))
                i_peak = max(i_peak, x[0], x[1], x[2])
                w_peak = max(w_peak, abs(x[3]))
            peak[0], peak[1] = i_peak, w_peak
            return x

        return step

    def angle_speed(self, x: tuple[float, ...]) -> tuple[float, float]:
        return x[srm.THETA], x[srm.OMEGA]

    def phase_currents(self, x: tuple[float, ...]) -> tuple[float, float, float]:
        return x[0], x[1], x[2]

    def command(self, u_a: float, u_b: float, u_c: float) -> tuple[tuple[float, ...], bool]:
        v = self.v_dc
        clipped = tuple(v if u > v else -v if u < -v else u for u in (u_a, u_b, u_c))
        return clipped, clipped != (u_a, u_b, u_c)

    def outputs_off(self) -> tuple[float, ...]:
        if self.sc.plant.safe_state == "short":  # the zero-voltage freewheeling loop
            return (0.0, 0.0, 0.0)
        return (-self.v_dc, -self.v_dc, -self.v_dc)

    def full_input(self, u: tuple[float, ...], t_load: float) -> tuple[float, ...]:
        if self.open:
            u = tuple(-self.v_dc if k in self.open else u[k] for k in range(3))
        return (u[0], u[1], u[2], t_load)

    def trace_row(self, t: float, x: tuple[float, ...], u: tuple[float, ...],
                  t_load: float) -> tuple[float, ...]:
        return (t, *x, srm.torque(x, self.params), t_load, *u)  # type: ignore[arg-type]

    def open_phase(self, x: tuple[float, ...], phase: str) -> tuple[float, ...]:
        k = PHASE_INDEX[phase]
        self.open.add(k)  # the bridge leg cannot drive it; the diodes take its current away
        return x

    def drift(self, parameter: str, factor: float) -> None:
        name = DRIFTABLE[parameter]  # the scenario refused any other
        self.params = dataclasses.replace(self.params, **{name: getattr(self.base, name) * factor})
