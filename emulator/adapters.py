"""What the emulator node needs of a plant: one adapter per motor kind.

The node owns timing, frames, faults and the safe state; an adapter owns the motor's state,
the inverter it sits behind, its sensors' raw values and its trace columns.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any, Protocol

from drive_hil.scenario import Scenario
from drive_hil.wire.transforms import dq_to_abc, inverse_park, park
from emulator.inverter import limit_star_voltage
from emulator.plant import pmsm, srm

TWO_PI = 2.0 * math.pi
RPM = TWO_PI / 60.0
PHASE_ANGLE = {"a": 0.0, "b": TWO_PI / 3.0, "c": -TWO_PI / 3.0}
PHASE_INDEX = {"a": 0, "b": 1, "c": 2}


class PlantAdapter(Protocol):
    trace_names: tuple[str, ...]
    params: Any

    def initial(self) -> tuple[float, ...]: ...
    def stepper(self) -> Callable[..., Any]: ...
    def angle_speed(self, x: tuple[float, ...]) -> tuple[float, float]: ...
    def phase_currents(self, x: tuple[float, ...]) -> tuple[float, float, float]: ...
    def command(self, u_a: float, u_b: float, u_c: float) -> tuple[tuple[float, ...], bool]: ...
    def outputs_off(self) -> tuple[float, ...]: ...
    def full_input(self, u: tuple[float, ...], t_load: float) -> tuple[float, ...]: ...
    def trace_row(self, t: float, x: tuple[float, ...], u: tuple[float, ...],
                  t_load: float) -> tuple[float, ...]: ...
    def open_phase(self, x: tuple[float, ...], phase: str) -> tuple[float, ...]: ...
    def drift(self, parameter: str, factor: float) -> None: ...


class PmsmAdapter:
    """PMSM behind a two-level bridge: commands become a stationary-frame voltage vector
    limited to v_dc / sqrt(3); outputs off is the zero voltage vector."""

    trace_names = ("t", *pmsm.STATE_NAMES, "t_e", "t_load", "u_d", "u_q")

    def __init__(self, sc: Scenario) -> None:
        self.sc = sc
        self.base = sc.plant_params()
        self.params = self.base
        self.v_dc = sc.plant.v_dc

    def initial(self) -> tuple[float, ...]:
        return (0.0, 0.0, self.sc.plant.initial_speed_rpm * RPM, 0.0)

    def stepper(self) -> Callable[..., Any]:
        return pmsm.make_stepper(self.params, self.sc.run.control_period_s,
                                 self.sc.plant.substeps)

    def angle_speed(self, x: tuple[float, ...]) -> tuple[float, float]:
        return x[pmsm.THETA_M], x[pmsm.OMEGA_M]

    def phase_currents(self, x: tuple[float, ...]) -> tuple[float, float, float]:
        return dq_to_abc(x[pmsm.I_D], x[pmsm.I_Q], self.params.n_p * x[pmsm.THETA_M])

    def command(self, u_a: float, u_b: float, u_c: float) -> tuple[tuple[float, ...], bool]:
        ua, ub, sat = limit_star_voltage(u_a, u_b, u_c, self.v_dc)
        return (ua, ub), sat

    def outputs_off(self) -> tuple[float, ...]:
        return (0.0, 0.0)

    def full_input(self, u: tuple[float, ...], t_load: float) -> tuple[float, ...]:
        return (u[0], u[1], t_load)

    def trace_row(self, t: float, x: tuple[float, ...], u: tuple[float, ...],
                  t_load: float) -> tuple[float, ...]:
        p = self.params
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
        if parameter == "r_s":
            self.params = dataclasses.replace(self.params, r_s=self.base.r_s * factor)
        else:
            self.params = dataclasses.replace(self.params, psi_m=self.base.psi_m * factor)


class SrmAdapter:
    """SRM behind three asymmetric half bridges: each phase voltage limited to +-v_dc, the
    current clamped at zero by the diodes; outputs off is every switch open, so a phase that
    still carries current sees -v_dc through its diodes until the current is zero."""

    trace_names = ("t", *srm.STATE_NAMES, "t_e", "t_load", "u_1", "u_2", "u_3")

    def __init__(self, sc: Scenario) -> None:
        self.sc = sc
        self.base = sc.srm_params()
        self.params = self.base
        self.v_dc = sc.plant.v_dc
        self.open: set[int] = set()

    def initial(self) -> tuple[float, ...]:
        return (0.0, 0.0, 0.0, self.sc.plant.initial_speed_rpm * RPM, 0.0)

    def stepper(self) -> Callable[..., Any]:
        return srm.make_stepper(self.params, self.sc.run.control_period_s,
                                self.sc.plant.substeps)

    def angle_speed(self, x: tuple[float, ...]) -> tuple[float, float]:
        return x[srm.THETA], x[srm.OMEGA]

    def phase_currents(self, x: tuple[float, ...]) -> tuple[float, float, float]:
        return x[0], x[1], x[2]

    def command(self, u_a: float, u_b: float, u_c: float) -> tuple[tuple[float, ...], bool]:
        v = self.v_dc
        clipped = tuple(v if u > v else -v if u < -v else u for u in (u_a, u_b, u_c))
        return clipped, clipped != (u_a, u_b, u_c)

    def outputs_off(self) -> tuple[float, ...]:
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
        if parameter != "r_s":
            return
        self.params = dataclasses.replace(self.params, r=self.base.r * factor)


def make_adapter(sc: Scenario) -> PmsmAdapter | SrmAdapter:
    return SrmAdapter(sc) if sc.motor.kind == "srm" else PmsmAdapter(sc)
