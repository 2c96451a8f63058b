"""The PMSM both peers may know: its parameters (seed 001, Kim, Baik, Joo, Youn, KAIST) and
the estimates its adaptive controller publishes.

The plant (``drive_hil.emulator.plant.pmsm``) integrates these parameters; a model-based
controller (``drive_hil.controller.laws.pmsm_iol``) takes the same dataclass as its model of
the machine. Neither peer imports the other: both import this.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from drive_hil.config import choice, limit, nonneg

#: EstimateSet value (DBC value table) -> the ControllerEstimates signals it carries
ESTIMATE_SETS: dict[str, tuple[str, ...]] = {"PMSM": ("R_s_hat", "Psi_m_hat", "T_L_hat")}
#: parameter_drift faults this motor takes: fault parameter -> PmsmParams field
DRIFTABLE: dict[str, str] = {"r_s": "r_s", "psi_m": "psi_m"}


@dataclass(frozen=True)
class PmsmParams:
    """PMSM parameters, SI units.

    r_s, l_d, l_q, psi_m: seed 001 section IV (R_s = 1.07 ohm, L_q = 4.6 mH, L_d = 2.3 mH,
    lambda_m = 0.2 Wb). The seed gives no pole pairs, inertia or friction; chosen for a
    typical 1 kW, 8-pole servo of that flux linkage: n_p = 4, j = 1.0e-3 kg m^2 (rotor plus a
    light coupled load), b = 1.0e-4 N m s/rad. Torque constant 3/2 n_p psi_m = 1.2 N m/A,
    so the seed's 1 N m load needs 0.83 A of q current.
    """

    r_s: float = 1.07  # stator resistance [ohm]
    l_d: float = 2.3e-3  # d-axis inductance [H]
    l_q: float = 4.6e-3  # q-axis inductance [H]
    psi_m: float = 0.2  # permanent-magnet flux linkage lambda_m [Wb]
    n_p: int = 4  # pole pairs P
    j: float = 1.0e-3  # rotor inertia [kg m^2]
    b: float = 1.0e-4  # viscous friction [N m s/rad]

    def __post_init__(self) -> None:
        for name in ("r_s", "l_d", "l_q", "psi_m", "j"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"PMSM parameter {name} must be a positive number, got {v!r}")
        if not (isinstance(self.n_p, int) and self.n_p >= 1):
            raise ValueError(f"PMSM parameter n_p must be a positive integer, got {self.n_p!r}")
        if not (math.isfinite(self.b) and self.b >= 0):
            raise ValueError(f"PMSM parameter b must be >= 0, got {self.b!r}")


# ---- the PMSM's own settings: its keys of [controller], [controller.estimate], [criteria]

@dataclass(frozen=True)
class PmsmEstimateSettings:
    """Seed 001's estimators (``[controller.estimate]``); each can be switched off alone."""

    load: bool = False  # MRAS load torque (eqs. 13-15)
    flux: bool = False  # psi_m from the current observer (eq. 20)
    resistance: bool = False  # r_s from the current observer (eq. 21)
    #: initial estimates (absent: the controller model's values; T_L: 0)
    r_s0: float | None = None
    psi_m0: float | None = None
    t_load0: float = 0.0
    #: MRAS PI gains on v' b (eq. 15); absent: the defaults of
    #: drive_hil.controller.laws.pmsm_mras.MrasGains, with their reasoning
    k_tp: float | None = field(default=None, metadata=nonneg())
    k_ti: float | None = field(default=None, metadata=nonneg())
    #: current observer pole shift and the PI gains of eqs. 20-21; absent: ObserverGains'
    g: float | None = field(default=None, metadata=nonneg())
    k_fp: float | None = field(default=None, metadata=nonneg())
    k_fi: float | None = field(default=None, metadata=nonneg())
    k_rp: float | None = field(default=None, metadata=nonneg())
    k_ri: float | None = field(default=None, metadata=nonneg())


@dataclass(frozen=True)
class PmsmControllerSettings:
    """The input-output linearizing controller's gains (``[controller]``)."""

    #: outer linear law of seed 001 eq. 10: s^2 + k_w2 s + k_w1 (and k_id for i_d)
    k_w1: float = field(default=10000.0, metadata=nonneg())
    k_w2: float = field(default=140.0, metadata=nonneg())
    #: integral of the speed error (removes the load's steady error until T_L is estimated)
    k_w0: float = field(default=2.0e5, metadata=nonneg())
    k_id: float = field(default=1000.0, metadata=nonneg())
    #: integral of the i_d error (not in the paper; for periods well above 0.1 ms)
    k_id0: float = field(default=0.0, metadata=nonneg())
    #: "continuous": seed 001's law and observer evaluated at each sample, as the paper
    #: writes them; "sampled": both on the sampled plant (the held voltage vector turning
    #: in the rotor frame over the period) and, in real time, on the currents predicted to
    #: the next sample, where the command takes effect. For periods well above 0.1 ms
    discretization: str = field(default="continuous", metadata=choice("continuous", "sampled"))
    estimate: PmsmEstimateSettings = field(default_factory=PmsmEstimateSettings)


@dataclass(frozen=True)
class PmsmCriteria:
    """The PMSM's own pass criterion (``[criteria]``): the mean i_d error over the final
    window, against ``reference.i_d_a``."""

    i_d_final_error_a: float = field(default=0.05, metadata=limit(exclusive=True))
