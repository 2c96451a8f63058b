"""Speed reference profiles: omega*(t) with its first two derivatives (mechanical rad/s).

The input-output linearizing law of seed 001 (eq. 10) uses omega*, d omega*/dt and
d^2 omega*/dt^2; the profiles here are piecewise polynomial so all three exist.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from drive_hil.config import ReferenceConfig
from drive_hil.units import RPM


class SpeedReference:
    """step: jump to speed_rpm at start_s; ramp: linear rise over ramp_s and hold;
    trapezoid: rise over ramp_s, hold for hold_s, fall back to 0 over ramp_s."""

    def __init__(self, cfg: ReferenceConfig) -> None:
        self.cfg = cfg
        self.w_top = cfg.speed_rpm * RPM

    def __call__(self, t: float) -> tuple[float, float, float]:
        c = self.cfg
        tau = t - c.start_s
        if tau < 0.0:
            return 0.0, 0.0, 0.0
        if c.kind == "step":
            return self.w_top, 0.0, 0.0
        slope = self.w_top / c.ramp_s
        if tau < c.ramp_s:
            return slope * tau, slope, 0.0
        if c.kind == "ramp":
            return self.w_top, 0.0, 0.0
        tau -= c.ramp_s
        if tau < c.hold_s:
            return self.w_top, 0.0, 0.0
        tau -= c.hold_s
        if tau < c.ramp_s:
            return self.w_top - slope * tau, -slope, 0.0
        return 0.0, 0.0, 0.0

    def speed(self, t: float) -> float:
        return self(t)[0]


def reference_column(cfg: ReferenceConfig) -> Callable[[np.ndarray], np.ndarray]:
    """omega*(t) of these times [mechanical rad/s]: trace.npz's ``omega_ref`` column."""
    ref = SpeedReference(cfg)
    return lambda t: np.fromiter((ref.speed(float(x)) for x in t), dtype=float, count=len(t))
