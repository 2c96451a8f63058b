"""The generic classical RK4 stepper for any ``derivatives(x, u, params)``.

A new motor kind starts here: its plant is pure ``derivatives``, and ``rk4_stepper`` makes
the emulator's stepper from it. The PMSM and SRM keep hand-unrolled steppers (measured: they
are what keeps the real-time budget), tested against this one.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

State = tuple[float, ...]
Derivatives = Callable[[Any, Any, Any], Sequence[float]]


def rk4_stepper(derivatives: Derivatives, params: Any, dt: float,
                substeps: int) -> Callable[[State, Any], State]:
    """``step(x, u)``: ``dt`` seconds in ``substeps`` classical RK4 steps, ``u`` held."""
    if substeps < 1 or not dt > 0:
        raise ValueError("rk4_stepper needs dt > 0 and at least one substep")
    h = dt / substeps
    h2, h6 = 0.5 * h, h / 6.0

    def step(x: State, u: Any) -> State:
        f, p = derivatives, params
        for _ in range(substeps):
            k1 = f(x, u, p)
            k2 = f(tuple(a + h2 * b for a, b in zip(x, k1, strict=True)), u, p)
            k3 = f(tuple(a + h2 * b for a, b in zip(x, k2, strict=True)), u, p)
            k4 = f(tuple(a + h * b for a, b in zip(x, k3, strict=True)), u, p)
            x = tuple(a + h6 * (b1 + 2.0 * (b2 + b3) + b4)
                      for a, b1, b2, b3, b4 in zip(x, k1, k2, k3, k4, strict=True))
        return x

    return step


__all__ = ["Derivatives", "State", "rk4_stepper"]
