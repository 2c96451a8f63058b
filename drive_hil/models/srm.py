"""The 6/4 switched reluctance motor both peers may know (seed 000, NSC 88-2212-E-009-032):
its parameters, phase geometry, the controller's fundamental model (section 3.2) and the
estimates its adaptive controller publishes.

The plant (``drive_hil.emulator.plant.srm``) integrates :class:`SrmParams`; the controller's
laws work on :class:`SrmModel`. Neither peer imports the other: both import this.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from drive_hil.config import choice, limit, nonneg, positive

PHASE_SHIFT = 2.0 * math.pi / 3.0

#: EstimateSet value (DBC value table) -> the ControllerEstimates signals it carries; a row of
#: the estimate series is complete when the last set arrives
#: parameter_drift faults this motor takes: fault parameter -> SrmParams field (r_s, the
#: PMSM's name for the winding resistance, maps to the SRM's r; it has no magnet flux)
DRIFTABLE: dict[str, str] = {"r": "r", "r_s": "r"}
ESTIMATE_SETS: dict[str, tuple[str, ...]] = {
    "SRM_ELECTRICAL": ("R_hat", "C0_hat", "C1_hat"),
    "SRM_MECHANICAL": ("J_hat", "B_hat"),
}


@dataclass(frozen=True)
class SrmParams:
    """SRM parameters, SI units. The seed gives no numbers; this is a 6/4 machine of about
    4 kW sized to carry the seed's 40 N m peak load with margin:

    - inductance from 6.16 mH (unaligned) to 58.24 mH (aligned): psi_s a0 = 35 mH and
      psi_s a1 = 25 mH give the fundamental (10 to 60 mH alone); a2 and a3 lower the
      unaligned end by 3.85 mH and the aligned end by 1.75 mH, a sharper unaligned minimum
      (psi_s (a0 -+ a1 - a2 -+ a3) at the two positions);
    - peak dL/dtheta = n_r psi_s (a1 + ...) about 0.1 H/rad, so 40 N m needs about 28 A in one
      phase at the best angle and 45 A across a commutation: i_max 60 A is the margin;
    - r 0.3 ohm, v_dc 200 V (back EMF dL/dtheta omega I is 140 V at 28 A and 50 rad/s);
    - j 0.05 kg m^2 (rotor and load), b 0.01 N m s/rad.

    ``psi_s`` scales the Fourier coefficients (H), ``a0..a3`` are dimensionless, as in the seed.
    """

    n_r: int = 4
    r: float = 0.3
    psi_s: float = 0.035
    a0: float = 1.0
    a1: float = 0.714
    a2: float = 0.08
    a3: float = 0.03
    j: float = 0.05
    b: float = 0.01

    def __post_init__(self) -> None:
        for name in ("r", "psi_s", "a0", "j"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"SRM parameter {name} must be a positive number, got {v!r}")
        if not (isinstance(self.n_r, int) and self.n_r >= 1):
            raise ValueError(f"SRM parameter n_r must be a positive integer, got {self.n_r!r}")
        if self.a0 <= abs(self.a1) + abs(self.a2) + abs(self.a3):
            raise ValueError("SRM inductance must stay positive: a0 > |a1| + |a2| + |a3|")
        if not (math.isfinite(self.b) and self.b >= 0):
            raise ValueError(f"SRM parameter b must be >= 0, got {self.b!r}")

    @property
    def matched(self) -> SrmParams:
        """The same machine with a2 = a3 = 0: exactly the controller's model (seed 000, 3.2)."""
        return SrmParams(self.n_r, self.r, self.psi_s, self.a0, self.a1, 0.0, 0.0, self.j, self.b)


def phase_angle(theta: float, j: int, n_r: int) -> float:
    return n_r * theta - j * PHASE_SHIFT  # j = 0, 1, 2 for phases 1, 2, 3


@dataclass(frozen=True)
class SrmModel:
    """What a controller knows of the machine (seed 000, section 3.2): the fundamental of the
    inductance, L_j = c0 (1 - c1 cos theta_j) with c0 = psi_s a0, c1 = a1 / a0."""

    n_r: int
    r: float
    c0: float
    c1: float
    j: float
    b: float

    @classmethod
    def of(cls, p: SrmParams) -> SrmModel:
        return cls(p.n_r, p.r, p.psi_s * p.a0, p.a1 / p.a0, p.j, p.b)

    def perturbed(self, e: float) -> SrmModel:
        """The model a controller starts from when it is ``e`` wrong (``controller.model_error``):
        r, J, B high by e, c0 low by e, c1 low by e / 2."""
        return SrmModel(self.n_r, self.r * (1 + e), self.c0 * (1 - e), self.c1 * (1 - e / 2),
                        self.j * (1 + e), self.b * (1 + e))

    def inductance(self, th_j: float) -> float:
        return self.c0 * (1.0 - self.c1 * math.cos(th_j))

    def dl(self, th_j: float) -> float:
        return self.n_r * self.c0 * self.c1 * math.sin(th_j)


# ---- the SRM's own settings: its keys of [controller] and [criteria]

@dataclass(frozen=True)
class SrmControllerSettings:
    """Seed 000's controller (``[controller]``): commutation, update law, current gain K_I
    [1/s], speed-law bandwidths lambda_p, lambda_w [rad/s] (eq. 8), current command limit,
    balanced overlap."""

    commutator: str = field(default="simple", metadata=choice("simple", "balanced"))
    update_law: str = field(default="known", metadata=choice(
        "known", "lyapunov", "gradient", "normalized_gradient", "least_squares", "ls_forgetting"))
    #: adaptive laws: the adaptation gain (absent: the law's default) and how wrong the
    #: controller's model starts (0.2: r, J, B 20 % high, c0 20 % low, c1 10 % low)
    adapt_gain: float | None = field(default=None, metadata=nonneg())
    model_error: float = field(default=0.0, metadata={"min": -0.5, "max": 0.5})
    #: adaptive laws: gain on the integral of the speed error added to eq. 21 [1/s^3]
    #: (not in the seed: it removes the steady speed error that a model mismatch leaves
    #: under load; 0 is the law as printed). Below K_a K_w for stability.
    k_e0: float = field(default=0.0, metadata=nonneg())
    #: ls_forgetting: the forgetting factor lambda of eq. 34 [1/s]
    forgetting: float = field(default=0.5, metadata=nonneg())
    k_i: float = field(default=2000.0, metadata=positive())
    lambda_p: float = field(default=40.0, metadata=positive())
    lambda_w: float = field(default=40.0, metadata=positive())
    i_max: float = field(default=50.0, metadata=positive())
    overlap_deg: float = field(default=60.0, metadata={"min": 1.0, "max": 60.0})


@dataclass(frozen=True)
class SrmCriteria:
    """The SRM's own pass criterion (``[criteria]``): torque ripple at most (definition:
    drive_hil/motors/srm.py torque_ripple) over a centred window of ``ripple_window_s``."""

    torque_ripple: float = field(default=math.inf, metadata=limit(exclusive=True))
    ripple_window_s: float = field(default=0.02, metadata=positive())
