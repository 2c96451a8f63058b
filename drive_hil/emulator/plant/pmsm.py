"""Permanent-magnet synchronous motor in the rotor (d, q) frame.

Source: seed 001 (Kim, Baik, Joo, Youn, KAIST), eqs. 1-3 (OCR maps q to "m" and d to "a"),
written here with the mechanical speed as state (omega_e = n_p * omega_m):

    di_d/dt     = (u_d - r_s i_d + omega_e l_q i_q) / l_d
    di_q/dt     = (u_q - r_s i_q - omega_e l_d i_d - omega_e psi_m) / l_q
    T_e         = 3/2 n_p (psi_m i_q + (l_d - l_q) i_d i_q)
    domega_m/dt = (T_e - T_L - b omega_m) / j
    dtheta_m/dt = omega_m

The inverter holds the stationary-frame voltage (u_alpha, u_beta) over a control period, so
the input is (u_alpha, u_beta, T_L) and the Park rotation happens inside the derivative: the
rotor turns during the period and u_d, u_q rotate with it, as on a real drive.
"""

from __future__ import annotations

import math
from collections.abc import Callable

from drive_hil.models.pmsm import PmsmParams

# named state indices
I_D, I_Q, OMEGA_M, THETA_M = 0, 1, 2, 3
STATE_NAMES = ("i_d", "i_q", "omega_m", "theta_m")
# named input indices
U_ALPHA, U_BETA, T_LOAD = 0, 1, 2

State = tuple[float, float, float, float]


def torque(i_d: float, i_q: float, p: PmsmParams) -> float:
    """Electromagnetic torque [N m]."""
    return 1.5 * p.n_p * (p.psi_m * i_q + (p.l_d - p.l_q) * i_d * i_q)


def derivatives(x: State, u: tuple[float, float, float], p: PmsmParams) -> State:
    """dx/dt for state (i_d, i_q, omega_m, theta_m) and input (u_alpha, u_beta, T_L)."""
    i_d, i_q, omega_m, theta_m = x
    theta_e = p.n_p * theta_m
    c, s = math.cos(theta_e), math.sin(theta_e)
    u_d = u[0] * c + u[1] * s
    u_q = -u[0] * s + u[1] * c
    omega_e = p.n_p * omega_m
    di_d = (u_d - p.r_s * i_d + omega_e * p.l_q * i_q) / p.l_d
    di_q = (u_q - p.r_s * i_q - omega_e * (p.l_d * i_d + p.psi_m)) / p.l_q
    t_e = 1.5 * p.n_p * (p.psi_m * i_q + (p.l_d - p.l_q) * i_d * i_q)
    domega = (t_e - u[2] - p.b * omega_m) / p.j
    return di_d, di_q, domega, omega_m


def step(x: State, u: tuple[float, float, float], p: PmsmParams, dt: float, substeps: int) -> State:
    """Advance ``dt`` seconds with ``substeps`` classical RK4 steps, input held constant."""
    h = dt / substeps
    h2 = 0.5 * h
    h6 = h / 6.0
    f = derivatives
    for _ in range(substeps):
        k1 = f(x, u, p)
        k2 = f((x[0] + h2 * k1[0], x[1] + h2 * k1[1], x[2] + h2 * k1[2], x[3] + h2 * k1[3]), u, p)
        k3 = f((x[0] + h2 * k2[0], x[1] + h2 * k2[1], x[2] + h2 * k2[2], x[3] + h2 * k2[3]), u, p)
        k4 = f((x[0] + h * k3[0], x[1] + h * k3[1], x[2] + h * k3[2], x[3] + h * k3[3]), u, p)
        x = (
            x[0] + h6 * (k1[0] + 2.0 * (k2[0] + k3[0]) + k4[0]),
            x[1] + h6 * (k1[1] + 2.0 * (k2[1] + k3[1]) + k4[1]),
            x[2] + h6 * (k1[2] + 2.0 * (k2[2] + k3[2]) + k4[2]),
            x[3] + h6 * (k1[3] + 2.0 * (k2[3] + k3[3]) + k4[3]),
        )
    return x


def magnetic_energy(i_d: float, i_q: float, p: PmsmParams) -> float:
    """Energy stored in the winding inductances [J] (amplitude-invariant dq: factor 3/2)."""
    return 0.75 * (p.l_d * i_d * i_d + p.l_q * i_q * i_q)


def electrical_power(u_d: float, u_q: float, i_d: float, i_q: float) -> float:
    """Power into the three phases [W] in amplitude-invariant dq quantities."""
    return 1.5 * (u_d * i_d + u_q * i_q)


def make_stepper(p: PmsmParams, dt: float, substeps: int) -> Callable[
    [State, tuple[float, float, float]], State
]:
    """A fast ``step(x, u)`` for fixed parameters and period: the same RK4 as :func:`step`
    (same operations, same result to the last bit or two), with the derivative written out
    four times and the parameters bound once. It is the emulator's hot path: function calls
    cost more than the arithmetic here. tests/test_plant_pmsm.py checks it against
    :func:`step`; docs/performance.md has the numbers."""
    h = dt / substeps
    h2, h6 = 0.5 * h, h / 6.0
    n_p, r_s, l_d, l_q, psi, b = float(p.n_p), p.r_s, p.l_d, p.l_q, p.psi_m, p.b
    ild, ilq, ij = 1.0 / l_d, 1.0 / l_q, 1.0 / p.j
    kt = 1.5 * n_p
    dl = l_d - l_q
    cos, sin = math.cos, math.sin
    rng = range(substeps)

    def stepper(x: State, u: tuple[float, float, float]) -> State:
        i_d, i_q, w, th = x
        ua, ub, tl = u
        for _ in rng:
            te = n_p*th
            c = cos(te)
            s = sin(te)
            we = n_p*w
            a1 = (ua*c + ub*s - r_s*i_d + we*l_q*i_q)*ild
            b1 = (ub*c - ua*s - r_s*i_q - we*(l_d*i_d + psi))*ilq
            c1 = (kt*(psi + dl*i_d)*i_q - tl - b*w)*ij
            d1 = w
            x1 = i_d + h2*a1
            y1 = i_q + h2*b1
            w1 = w + h2*c1
            t1 = th + h2*d1
            te = n_p*t1
            c = cos(te)
            s = sin(te)
            we = n_p*w1
            a2 = (ua*c + ub*s - r_s*x1 + we*l_q*y1)*ild
            b2 = (ub*c - ua*s - r_s*y1 - we*(l_d*x1 + psi))*ilq
            c2 = (kt*(psi + dl*x1)*y1 - tl - b*w1)*ij
            d2 = w1
            x2 = i_d + h2*a2
            y2 = i_q + h2*b2
            w2 = w + h2*c2
            t2 = th + h2*d2
            te = n_p*t2
            c = cos(te)
            s = sin(te)
            we = n_p*w2
            a3 = (ua*c + ub*s - r_s*x2 + we*l_q*y2)*ild
            b3 = (ub*c - ua*s - r_s*y2 - we*(l_d*x2 + psi))*ilq
            c3 = (kt*(psi + dl*x2)*y2 - tl - b*w2)*ij
            d3 = w2
            x3 = i_d + h*a3
            y3 = i_q + h*b3
            w3 = w + h*c3
            t3 = th + h*d3
            te = n_p*t3
            c = cos(te)
            s = sin(te)
            we = n_p*w3
            a4 = (ua*c + ub*s - r_s*x3 + we*l_q*y3)*ild
            b4 = (ub*c - ua*s - r_s*y3 - we*(l_d*x3 + psi))*ilq
            c4 = (kt*(psi + dl*x3)*y3 - tl - b*w3)*ij
            i_d += h6*(a1 + 2.0*(a2 + a3) + a4)
            i_q += h6*(b1 + 2.0*(b2 + b3) + b4)
            w += h6*(c1 + 2.0*(c2 + c3) + c4)
            th += h6*(d1 + 2.0*(d2 + d3) + w3)
        return i_d, i_q, w, th
    return stepper
