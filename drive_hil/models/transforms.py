"""Clarke and Park transforms (amplitude-invariant), pure functions of floats.

Amplitude-invariant scaling: a balanced set of phase amplitudes A gives |(alpha, beta)| = A, so
the PMSM torque carries the factor 3/2. Zero-sequence components are dropped (three-wire star).
"""

from __future__ import annotations

import math

SQRT3 = math.sqrt(3.0)
INV_SQRT3 = 1.0 / SQRT3


def clarke(a: float, b: float, c: float) -> tuple[float, float]:
    """abc -> alpha, beta (zero sequence dropped)."""
    return (2.0 * a - b - c) / 3.0, (b - c) * INV_SQRT3


def inverse_clarke(alpha: float, beta: float) -> tuple[float, float, float]:
    """alpha, beta -> abc with no zero sequence."""
    hb = 0.5 * SQRT3 * beta
    return alpha, -0.5 * alpha + hb, -0.5 * alpha - hb


def park(alpha: float, beta: float, theta_e: float) -> tuple[float, float]:
    """alpha, beta -> d, q at electrical angle theta_e (d axis on the magnet's north pole)."""
    c, s = math.cos(theta_e), math.sin(theta_e)
    return alpha * c + beta * s, -alpha * s + beta * c


def inverse_park(d: float, q: float, theta_e: float) -> tuple[float, float]:
    c, s = math.cos(theta_e), math.sin(theta_e)
    return d * c - q * s, d * s + q * c


def abc_to_dq(a: float, b: float, c: float, theta_e: float) -> tuple[float, float]:
    return park(*clarke(a, b, c), theta_e)


def dq_to_abc(d: float, q: float, theta_e: float) -> tuple[float, float, float]:
    return inverse_clarke(*inverse_park(d, q, theta_e))
