"""Voltage-source inverter models: what the DC link lets through of a phase-voltage command,
and what the switching costs of it (dead time and device drops, averaged over a PWM period).

The open bridge (all switches off) is part of the plant, so that every integrator stage sees
its diodes: :mod:`drive_hil.emulator.plant.pmsm_open`."""

from __future__ import annotations

import math

from drive_hil.models.transforms import clarke


def limit_star_voltage(
    u_a: float, u_b: float, u_c: float, v_dc: float
) -> tuple[float, float, bool]:
    """Three-phase bridge driving a star-connected machine with floating neutral.

    The zero-sequence part of the command cannot drive current and is dropped; the remaining
    space vector is limited to the circle of linear space-vector modulation, radius
    v_dc / sqrt(3). Returns (u_alpha, u_beta, saturated).
    """
    u_alpha, u_beta = clarke(u_a, u_b, u_c)
    mag = math.hypot(u_alpha, u_beta)
    vmax = v_dc / math.sqrt(3.0)
    if mag > vmax:
        k = vmax / mag
        return u_alpha * k, u_beta * k, True
    return u_alpha, u_beta, False


def leg_error(i: float, duty: float, v_dc: float, dead_v: float, v_sw: float,
              v_d: float) -> float:
    """A two-level leg's terminal voltage minus its ideal average duty x v_dc, over one PWM
    period: a positive current flows through the upper switch (duty) and the lower diode
    (the rest), a negative one through the upper diode and the lower switch; during the dead
    time the diode of the current's direction conducts, which costs ``dead_v`` = t_d f_pwm
    v_dc against the current. Zero current: no error."""
    if i > 0.0:
        return -(dead_v + duty * v_sw + (1.0 - duty) * v_d)
    if i < 0.0:
        return dead_v + duty * v_d + (1.0 - duty) * v_sw
    return 0.0


def star_error(i_abc: tuple[float, float, float], u_abc: tuple[float, float, float],
               v_dc: float, dead_v: float, v_sw: float, v_d: float) -> tuple[float, float]:
    """The two-level bridge's error voltage vector (alpha, beta) for phase currents i_abc
    under star phase voltages u_abc (centred PWM: each leg's duty 1/2 + u / v_dc)."""
    e = []
    for i, u in zip(i_abc, u_abc, strict=True):
        d = 0.5 + u / v_dc
        d = 0.0 if d < 0.0 else (1.0 if d > 1.0 else d)
        e.append(leg_error(i, d, v_dc, dead_v, v_sw, v_d))
    return clarke(e[0], e[1], e[2])


def asymmetric_error(i: float, u: float, v_dc: float, v_sw: float, v_d: float) -> float:
    """An asymmetric half bridge's error (the SRM's): bipolar PWM between both switches on
    (v_dc - 2 v_sw) and both off (-v_dc - 2 v_d through the diodes), duty (1 + u / v_dc) / 2;
    no current, no error."""
    if i <= 0.0:
        return 0.0
    d = 0.5 * (1.0 + u / v_dc)
    d = 0.0 if d < 0.0 else (1.0 if d > 1.0 else d)
    return -2.0 * (d * v_sw + (1.0 - d) * v_d)
