"""The PMSM's currents from one sample to the next, as a sampled-data controller sees them.

Seed 001's law (eqs. 6-10) and observer (eqs. 17-21) are continuous-time. A controller runs
them once per period on the sampled currents, while the inverter holds the voltage vector
still in the stator frame and the rotor turns under it. In the rotor frame the held vector
turns back by omega_e h over the period, and the currents ripple inside it. The
continuous-time laws evaluated at the samples then carry errors that grow with the period:

- the observer's R_s bias goes as the period squared (0.6 % at 0.1 ms, 2 % at 0.2 ms, 47 %
  at 1 ms in seed 001's experiment, measured);
- the linearizing input misses the voltage the plant needs by about 0.3 V at 1 ms, so the
  MRAS load estimate (eq. 15), which absorbs every steady model error, ends 24 % off.

The one-period map, with the speed held over the period and the rotor-frame voltage exact
at ``aligned_at`` of the period (the controller's angle advance puts it at the middle),

    i(k+1) = Phi i(k) + M v + c

is affine in the currents and the command. :func:`current_map` integrates the current
equations of seed 001 (eqs. 1-2) for Phi, M and c together (two RK4 steps a period).
"""

from __future__ import annotations

import math
from typing import NamedTuple


class CurrentMap(NamedTuple):
    """``i(k+1) = phi @ (i_d, i_q) + m @ (v_d, v_q) + c`` over one period (row-major 2x2)."""

    phi: tuple[float, float, float, float]
    m: tuple[float, float, float, float]
    c: tuple[float, float]

    def apply(self, i_d: float, i_q: float, v_d: float, v_q: float) -> tuple[float, float]:
        p, m, c = self.phi, self.m, self.c
        return (p[0] * i_d + p[1] * i_q + m[0] * v_d + m[1] * v_q + c[0],
                p[2] * i_d + p[3] * i_q + m[2] * v_d + m[3] * v_q + c[1])


def current_map(omega_e: float, r_s: float, psi_m: float, l_d: float, l_q: float, dt: float,
                aligned_at: float = 0.5, steps: int = 2) -> CurrentMap:
    """The one-period map of the rotor-frame currents (see the module's docstring).

    di_d/dt = (v_d(t) - r_s i_d + omega_e l_q i_q) / l_d
    di_q/dt = (v_q(t) - r_s i_q - omega_e (l_d i_d + psi_m)) / l_q

    with (v_d, v_q)(t) the held vector turned by -omega_e (t - aligned_at dt), integrated by
    ``steps`` classical RK4 steps. The equations are linear with a constant matrix A, so
    one RK4 step is x -> P x + g with P = I + hA + (hA)^2/2 + (hA)^3/6 + (hA)^4/24 and g
    the step from rest under the forcing alone: Phi is P^steps, and M and c are the forced
    responses carried through P (written out in scalars: this runs once per period)."""
    h = dt / steps
    # hA
    b11, b12 = -h * r_s / l_d, h * omega_e * l_q / l_d
    b21, b22 = -h * omega_e * l_d / l_q, -h * r_s / l_q
    # (hA)^2, (hA)^3, (hA)^4
    c11, c12 = b11 * b11 + b12 * b21, b11 * b12 + b12 * b22
    c21, c22 = b21 * b11 + b22 * b21, b21 * b12 + b22 * b22
    d11, d12 = c11 * b11 + c12 * b21, c11 * b12 + c12 * b22
    d21, d22 = c21 * b11 + c22 * b21, c21 * b12 + c22 * b22
    e11, e12 = d11 * b11 + d12 * b21, d11 * b12 + d12 * b22
    e21, e22 = d21 * b11 + d22 * b21, d21 * b12 + d22 * b22
    p11 = 1.0 + b11 + c11 / 2.0 + d11 / 6.0 + e11 / 24.0
    p12 = b12 + c12 / 2.0 + d12 / 6.0 + e12 / 24.0
    p21 = b21 + c21 / 2.0 + d21 / 6.0 + e21 / 24.0
    p22 = 1.0 + b22 + c22 / 2.0 + d22 / 6.0 + e22 / 24.0
    # the back-EMF's constant forcing (0, emf): g = S (0, emf),
    # S = h (I + hA/2 + (hA)^2/6 + (hA)^3/24), of which the q column is needed
    s12 = h * (b12 / 2.0 + c12 / 6.0 + d12 / 24.0)
    s22 = h * (1.0 + b22 / 2.0 + c22 / 6.0 + d22 / 24.0)
    emf = -omega_e * psi_m / l_q
    ild, ilq = 1.0 / l_d, 1.0 / l_q
    t0 = aligned_at * dt
    a11, a12, a21, a22 = b11 / h, b12 / h, b21 / h, b22 / h

    def forced(f0: tuple[float, float], fm: tuple[float, float],
               f1: tuple[float, float]) -> tuple[float, float]:
        """One RK4 step from rest under a forcing that varies over the step."""
        k2d = fm[0] + 0.5 * h * (a11 * f0[0] + a12 * f0[1])
        k2q = fm[1] + 0.5 * h * (a21 * f0[0] + a22 * f0[1])
        k3d = fm[0] + 0.5 * h * (a11 * k2d + a12 * k2q)
        k3q = fm[1] + 0.5 * h * (a21 * k2d + a22 * k2q)
        k4d = f1[0] + h * (a11 * k3d + a12 * k3q)
        k4q = f1[1] + h * (a21 * k3d + a22 * k3q)
        return (h / 6.0 * (f0[0] + 2.0 * (k2d + k3d) + k4d),
                h / 6.0 * (f0[1] + 2.0 * (k2q + k3q) + k4q))

    phi = (1.0, 0.0, 0.0, 1.0)
    md, mq, cc = (0.0, 0.0), (0.0, 0.0), (0.0, 0.0)
    gc = (s12 * emf, s22 * emf)
    cs0, sn0 = math.cos(-omega_e * t0), math.sin(-omega_e * t0)
    for n in range(steps):
        tm, t1 = (n + 0.5) * h - t0, (n + 1) * h - t0
        csm, snm = math.cos(omega_e * tm), math.sin(omega_e * tm)
        cs1, sn1 = math.cos(omega_e * t1), math.sin(omega_e * t1)
        # a unit d command and a unit q command as the rotor sees them
        gd = forced((cs0 * ild, -sn0 * ilq), (csm * ild, -snm * ilq), (cs1 * ild, -sn1 * ilq))
        gq = forced((sn0 * ild, cs0 * ilq), (snm * ild, csm * ilq), (sn1 * ild, cs1 * ilq))
        md = (p11 * md[0] + p12 * md[1] + gd[0], p21 * md[0] + p22 * md[1] + gd[1])
        mq = (p11 * mq[0] + p12 * mq[1] + gq[0], p21 * mq[0] + p22 * mq[1] + gq[1])
        cc = (p11 * cc[0] + p12 * cc[1] + gc[0], p21 * cc[0] + p22 * cc[1] + gc[1])
        phi = (p11 * phi[0] + p12 * phi[2], p11 * phi[1] + p12 * phi[3],
               p21 * phi[0] + p22 * phi[2], p21 * phi[1] + p22 * phi[3])
        cs0, sn0 = cs1, sn1
    return CurrentMap(phi=phi, m=(md[0], mq[0], md[1], mq[1]), c=cc)
