"""Voltage-source inverter models: what the DC link lets through of a phase-voltage command."""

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
