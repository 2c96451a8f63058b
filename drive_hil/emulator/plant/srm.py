"""Three-phase 6/4 switched reluctance motor, magnetic saturation neglected.

Source: seed 000 (NSC 88-2212-E-009-032), eqs. 1-3 (the sign of u_j in the printed eq. 3 is an
OCR error; the form below is the physical one, checked by the energy balance in tests):

    theta_j   = n_r theta - (j - 1) 2 pi / 3                      (phase angle, j = 1, 2, 3)
    L_j       = psi_s (a0 - a1 cos theta_j - a2 cos 2 theta_j - a3 cos 3 theta_j)
    dL_j/dth  = n_r psi_s (a1 sin theta_j + 2 a2 sin 2 theta_j + 3 a3 sin 3 theta_j)
    L_j dI_j/dt = u_j - r I_j - (dL_j/dtheta) omega I_j
    T_e       = sum_j 1/2 I_j^2 dL_j/dtheta
    J domega/dt = T_e - b omega - T_L,   dtheta/dt = omega

An asymmetric half bridge drives each phase: the current cannot go negative and |u_j| <= v_dc
(the emulator limits the command). The diodes are part of the model, so that every integrator
stage sees them: in :func:`derivatives` (and the fast stepper) a phase carries I_j^+ =
max(I_j, 0), and a phase at zero current whose voltage would drive it negative stays at zero
(dI_j/dt = 0): it changes no flux and makes no torque. A step still clamps its result at
zero, for the step in which a current reaches zero.
"""

from __future__ import annotations

import math
from collections.abc import Callable

from drive_hil.models.srm import PHASE_SHIFT, SrmParams, phase_angle

# named state indices
I_1, I_2, I_3, OMEGA, THETA = 0, 1, 2, 3, 4
STATE_NAMES = ("i_1", "i_2", "i_3", "omega_m", "theta_m")

State = tuple[float, float, float, float, float]


def inductance(th_j: float, p: SrmParams) -> float:
    return p.psi_s * (p.a0 - p.a1 * math.cos(th_j) - p.a2 * math.cos(2 * th_j)
                      - p.a3 * math.cos(3 * th_j))


def d_inductance(th_j: float, p: SrmParams) -> float:
    """dL_j/dtheta (mechanical angle)."""
    return p.n_r * p.psi_s * (p.a1 * math.sin(th_j) + 2 * p.a2 * math.sin(2 * th_j)
                              + 3 * p.a3 * math.sin(3 * th_j))


def torque(x: State, p: SrmParams) -> float:
    return sum(0.5 * x[k] ** 2 * d_inductance(phase_angle(x[THETA], k, p.n_r), p)
               for k in range(3))


def derivatives(x: State, u: tuple[float, float, float, float], p: SrmParams) -> State:
    """dx/dt for state (I_1, I_2, I_3, omega, theta) and input (u_1, u_2, u_3, T_L).

    The diodes: no negative current carries torque (max(I, 0) in T_e), and :func:`step`
    clamps each current at zero at the end of every substep. Inside a substep the winding
    equation runs on the signed current, its smooth extension through zero, so that a step in
    which a current reaches zero is as accurate as any other (fourth order): a rule that held
    dI/dt at zero inside the RK4 stages left up to |dI/dt| h / 6 of current where the exact
    one is 0 (seed 000's plant, issue 25's measurement)."""
    w, th = x[OMEGA], x[THETA]
    di = []
    t_e = 0.0
    for k in range(3):
        thj = phase_angle(th, k, p.n_r)
        lj = inductance(thj, p)
        dl = d_inductance(thj, p)
        ik = x[k]
        di.append((u[k] - p.r * ik - dl * w * ik) / lj)
        if ik > 0.0:  # the diodes: a negative current flows nowhere and makes no torque
            t_e += 0.5 * ik * ik * dl
    dw = (t_e - p.b * w - u[3]) / p.j
    return di[0], di[1], di[2], dw, w


def step(x: State, u: tuple[float, float, float, float], p: SrmParams, dt: float,
         substeps: int) -> State:
    """RK4 substeps with the input held; each substep's currents are clamped at zero (the
    diodes), and :func:`derivatives` gives a negative current no torque."""
    h = dt / substeps
    f = derivatives
    for _ in range(substeps):
        k1 = f(x, u, p)
        k2 = f(tuple(a + 0.5 * h * b for a, b in zip(x, k1, strict=True)), u, p)  # type: ignore[arg-type]
        k3 = f(tuple(a + 0.5 * h * b for a, b in zip(x, k2, strict=True)), u, p)  # type: ignore[arg-type]
        k4 = f(tuple(a + h * b for a, b in zip(x, k3, strict=True)), u, p)  # type: ignore[arg-type]
        nx = [a + h / 6.0 * (b1 + 2 * b2 + 2 * b3 + b4)
              for a, b1, b2, b3, b4 in zip(x, k1, k2, k3, k4, strict=True)]
        for k in range(3):
            if nx[k] < 0.0:
                nx[k] = 0.0
        x = (nx[0], nx[1], nx[2], nx[3], nx[4])
    return x


def magnetic_coenergy_terms(x: State, p: SrmParams) -> float:
    """Stored magnetic energy 1/2 sum L_j I_j^2 [J] (linear magnetics: energy = coenergy)."""
    return sum(0.5 * inductance(phase_angle(x[THETA], k, p.n_r), p) * x[k] ** 2
               for k in range(3))


def make_stepper(p: SrmParams, dt: float, substeps: int) -> Callable[
    [State, tuple[float, float, float, float]], State
]:
    """A fast ``step(x, u)``: the same RK4 with the diodes as :func:`step`,
    parameters bound once and the derivative specialised to three phases (tests check it
    against step)."""
    h = dt / substeps
    h2, h6 = 0.5 * h, h / 6.0
    n_r, r, ps = float(p.n_r), p.r, p.psi_s
    a0, a1, a2, a3 = p.a0 * ps, p.a1 * ps, p.a2 * ps, p.a3 * ps
    d1, d2, d3 = n_r * a1, 2.0 * n_r * a2, 3.0 * n_r * a3
    ij, b = 1.0 / p.j, p.b
    cos, sin = math.cos, math.sin
    sh = (0.0, PHASE_SHIFT, 2.0 * PHASE_SHIFT)
    rng = range(substeps)

    def f(i1: float, i2: float, i3: float, w: float, th: float, u1: float, u2: float,
          u3: float, tl: float) -> tuple[float, float, float, float]:
        out = []
        te = 0.0
        for ik, uk, s in ((i1, u1, sh[0]), (i2, u2, sh[1]), (i3, u3, sh[2])):
            t1 = n_r * th - s
            c1, s1 = cos(t1), sin(t1)
            c2, s2 = c1 * c1 - s1 * s1, 2.0 * s1 * c1
            c3, s3 = c2 * c1 - s2 * s1, s2 * c1 + c2 * s1
            lj = a0 - a1 * c1 - a2 * c2 - a3 * c3
            dl = d1 * s1 + d2 * s2 + d3 * s3
            out.append((uk - r * ik - dl * w * ik) / lj)
            if ik > 0.0:  # the diodes, as in derivatives(): no torque from a negative current
                te += 0.5 * ik * ik * dl
        return out[0], out[1], out[2], (te - b * w - tl) * ij

    def stepper(x: State, u: tuple[float, float, float, float]) -> State:
        i1, i2, i3, w, th = x
        u1, u2, u3, tl = u
        for _ in rng:
            k1 = f(i1, i2, i3, w, th, u1, u2, u3, tl)
            k2 = f(i1 + h2 * k1[0], i2 + h2 * k1[1], i3 + h2 * k1[2], w + h2 * k1[3],
                   th + h2 * w, u1, u2, u3, tl)
            w2 = w + h2 * k1[3]
            k3 = f(i1 + h2 * k2[0], i2 + h2 * k2[1], i3 + h2 * k2[2], w + h2 * k2[3],
                   th + h2 * w2, u1, u2, u3, tl)
            w3 = w + h2 * k2[3]
            k4 = f(i1 + h * k3[0], i2 + h * k3[1], i3 + h * k3[2], w + h * k3[3],
                   th + h * w3, u1, u2, u3, tl)
            w4 = w + h * k3[3]
            i1 += h6 * (k1[0] + 2.0 * (k2[0] + k3[0]) + k4[0])
            i2 += h6 * (k1[1] + 2.0 * (k2[1] + k3[1]) + k4[1])
            i3 += h6 * (k1[2] + 2.0 * (k2[2] + k3[2]) + k4[2])
            th += h6 * (w + 2.0 * (w2 + w3) + w4)
            w += h6 * (k1[3] + 2.0 * (k2[3] + k3[3]) + k4[3])
            i1 = i1 if i1 > 0.0 else 0.0
            i2 = i2 if i2 > 0.0 else 0.0
            i3 = i3 if i3 > 0.0 else 0.0
        return i1, i2, i3, w, th

    return stepper
