"""Control of the SRM (seed 000, sections 3.2-3.4): commutation, feedback-linearizing current
control, speed law. Pure computation with ``reset()``, no bus.

Controller model (section 3.2): the inductance's fundamental only,
L_j = c0 (1 - c1 cos theta_j) with c0 = psi_s a0, c1 = a1 / a0, so
dL_j/dtheta = n_r c0 c1 sin theta_j. On the full plant (a2, a3 != 0) this is approximate.

* Current control (eqs. 5, 6, 9): u_j = r I_j + (dL_j/dtheta) omega I_j + L_j v_j with
  v_j = -K_I (I_j - I_j^d) + (dI_j^d/dtheta) omega; the last term is the commutator's ramp
  slope times omega (eqs. 38-39), zero for the simple commutator.
* Torque to current (eq. 7): I^d = sqrt(2 T / (dL/dtheta)) in a phase whose dL/dtheta has the
  sign of T.
* Speed law (eq. 8): T_d = J (alpha_d - (lambda_p + lambda_w) e_w - lambda_p lambda_w int e_w).

Commutators, in each phase's angle theta_j (electrical):

* ``simple``: the one phase whose dL/dtheta has the torque's sign and is largest carries all of
  T_d; the others are driven to zero (eq. 9). Phases switch every step angle (30 deg mech).
* ``balanced`` (after Wallace and Taylor, seed eqs. 10-14): around each switching angle, where
  the outgoing and the incoming phase need the same current for T_d / 2 (eq. 10), the torque
  share moves linearly in angle from one to the other over ``overlap_deg`` (electrical): the
  incoming current rises (I_R), the outgoing falls (I_F), each to the current of its share,
  and the current law gets dI^d/dtheta times omega as feed-forward.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from drive_hil.models.srm import PHASE_SHIFT, SrmModel
from drive_hil.units import TWO_PI


def phase_current(share: float, t_d: float, dl: float) -> float:
    """Eq. 7: the current that makes ``share`` of the torque T_d in a phase with |dL/dtheta| =
    ``dl``, I = sqrt(2 share |T_d| / dl)."""
    return math.sqrt(2.0 * share * abs(t_d) / dl)


def _wrap(a: float) -> float:
    return a % TWO_PI


def shares(theta_m: float, torque_sign: float, m: SrmModel, commutator: str,
           overlap: float) -> tuple[list[float], list[float]]:
    """Torque share of each phase and its derivative in the mechanical angle."""
    phases = [_wrap(m.n_r * theta_m - k * PHASE_SHIFT) for k in range(3)]
    # motoring phases have theta_j in (0, pi) for positive torque, (pi, 2 pi) for negative
    base = 0.0 if torque_sign >= 0 else math.pi
    rel = [_wrap(p - base) for p in phases]  # within (0, pi): this phase can help
    s = [0.0, 0.0, 0.0]
    ds = [0.0, 0.0, 0.0]
    if commutator == "simple":
        k = max(range(3), key=lambda i: math.sin(rel[i]) if rel[i] < math.pi else -2.0)
        s[k] = 1.0
        return s, ds
    # balanced: a phase's selected interval is rel in [pi/6, 5 pi/6) (120 deg electrical);
    # its share rises over [pi/6 - w/2, pi/6 + w/2) and falls over [5pi/6 - w/2, 5pi/6 + w/2)
    half = 0.5 * overlap
    lo, hi = math.pi / 6.0, 5.0 * math.pi / 6.0
    for i, a in enumerate(rel):
        if lo - half <= a < lo + half:
            s[i] = (a - (lo - half)) / overlap
            ds[i] = m.n_r / overlap
        elif lo + half <= a < hi - half:
            s[i] = 1.0
        elif hi - half <= a < hi + half:
            s[i] = 1.0 - (a - (hi - half)) / overlap
            ds[i] = -m.n_r / overlap
    return s, ds


@dataclass(frozen=True)
class SrmGains:
    k_i: float = 2000.0
    lambda_p: float = 40.0
    lambda_w: float = 40.0
    i_max: float = 50.0


class SrmControl:
    """Speed law, commutator and feedback-linearizing current control with known parameters
    (``controller.update_law = known``)."""

    def __init__(self, model: SrmModel, gains: SrmGains, commutator: str, overlap_deg: float,
                 v_max: float, dt: float) -> None:
        self.m = model
        self.g = gains
        self.commutator = commutator
        self.overlap = math.radians(overlap_deg)
        self.v_max = v_max
        self.dt = dt
        self.reset()

    def reset(self) -> None:
        self.integral = 0.0
        self.t_d = 0.0
        self.i_ref = (0.0, 0.0, 0.0)

    def torque_demand(self, omega: float, w_ref: tuple[float, float, float]) -> float:
        g, m = self.g, self.m
        e = omega - w_ref[0]
        t_d = m.j * (w_ref[1] - (g.lambda_p + g.lambda_w) * e
                     - g.lambda_p * g.lambda_w * self.integral)
        self.integral += e * self.dt
        return t_d

    def currents(self, theta: float, t_d: float) -> tuple[list[float], list[float]]:
        """Phase current commands for T_d (eq. 7 per share) and their angle derivatives."""
        m = self.m
        s, ds = shares(theta, t_d, m, self.commutator, self.overlap)
        i_d, di_d = [0.0] * 3, [0.0] * 3
        for k in range(3):
            if s[k] <= 0.0:
                continue
            th = m.n_r * theta - k * PHASE_SHIFT
            dl = abs(m.dl(th))
            if dl < 1e-6:
                continue
            i = phase_current(s[k], t_d, dl)
            i_d[k] = min(i, self.g.i_max)
            if i < self.g.i_max and s[k] > 1e-9:
                # d/dtheta of sqrt(2 s T / dL): the share's ramp (the dL part is slower)
                di_d[k] = i * 0.5 * ds[k] / s[k]
        return i_d, di_d

    def update(self, theta: float, omega: float, i_meas: tuple[float, float, float],
               w_ref: tuple[float, float, float]) -> tuple[float, float, float]:
        m, g = self.m, self.g
        t_d = self.torque_demand(omega, w_ref)
        self.t_d = t_d
        i_d, di_d = self.currents(theta, t_d)
        self.i_ref = (i_d[0], i_d[1], i_d[2])
        u = []
        for k in range(3):
            th = m.n_r * theta - k * PHASE_SHIFT
            ik = i_meas[k]
            v = -g.k_i * (ik - i_d[k]) + di_d[k] * omega
            uk = m.r * ik + m.dl(th) * omega * ik + m.inductance(th) * v
            u.append(max(-self.v_max, min(self.v_max, uk)))
        return u[0], u[1], u[2]
