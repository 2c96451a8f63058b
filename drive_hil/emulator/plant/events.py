"""Locating an event inside an integrator step, for the models whose constraints switch
(a diode that blocks, a rotor that sticks)."""

from __future__ import annotations

from collections.abc import Callable


def illinois(guard_at: Callable[[float], float], h: float, g_a: float, g_b: float, tol: float,
             max_iter: int) -> float:
    """The time in (0, h) at which a guard crosses zero: the Illinois variant of regula
    falsi. ``guard_at(t)`` integrates from the step's start to t and returns the guard there;
    ``g_a`` > 0 is the guard at 0 and ``g_b`` < 0 the one at h. Stops within ``tol`` of zero
    or after ``max_iter`` evaluations. The compiled engine has the same loop
    (pmsm_plant.h's ob_locate), operation for operation."""
    a, b, side, t = 0.0, h, 0, h
    for _ in range(max_iter):
        t = (a * g_b - b * g_a) / (g_b - g_a)
        g_t = guard_at(t)
        if -tol < g_t < tol:
            break
        if g_t > 0.0:
            a, g_a = t, g_t
            if side == 1:
                g_b *= 0.5
            side = 1
        else:
            b, g_b = t, g_t
            if side == -1:
                g_a *= 0.5
            side = -1
    return t
