"""Input-output linearization of the PMSM (seed 001, eqs. 1-10), outputs omega_e and i_d.

Derived here from the plant model of seed 001 (eqs. 1-3), keeping the friction term the
paper's f(x) drops (omega_e electrical, a = 3/2 n_p^2 / j, dL = l_d - l_q):

    y1 = omega_e
    y2 = L_f h1 = a (psi_m i_q + dL i_d i_q) - (n_p/j) T_L_hat - (b/j) omega_e
    y3 = i_d
    dy2/dt = alpha_q v_q + alpha_d v_d + F2,  alpha_q = a (psi_m + dL i_d)/l_q,
                                              alpha_d = a dL i_q / l_d
    dy3/dt = v_d / l_d + F3,                  F3 = (-r_s i_d + omega_e l_q i_q) / l_d

so with the decoupling matrix D(x) = [[alpha_q, alpha_d], [0, 1/l_d]] (eq. 7) the linearizing
input (eq. 6) gives dy2/dt = u1, dy3/dt = u2. D is singular where psi_m + dL i_d = 0 (eq. 8,
the demagnetizing d current): the law keeps |psi_m + dL i_d| at least ``singular_margin``
times psi_m. Outer laws, eq. 10:

    u1 = -k_w1 (y1 - w*) - k_w2 (y2 - dw*) + ddw* - k_w0 * integral(y1 - y1M)
    u2 = -k_id (y3 - i_d*) + di_d*

with the reference model of eq. 11 (y1M, y2M driven by the same outer law) integrated
alongside. The integral term k_w0 is *not* in the paper: until the load torque is estimated
(MRAS, eqs. 13-15) it is what removes the steady speed error a load leaves. It integrates the
error against the reference model, not against the command, so it stays at zero while the
linearized plant follows the model (no overshoot from a step command) and only acts on a
disturbance. With k_w0 = 0 and the estimator on, the law is the paper's. The integral stops
while the voltage saturates (anti-windup).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from drive_hil.controller.laws.pmsm_sampled import CurrentMap
from drive_hil.models.pmsm import PmsmParams


@dataclass(frozen=True)
class IolGains:
    k_w1: float = 10000.0
    k_w2: float = 140.0
    k_w0: float = 0.0
    k_id: float = 1000.0
    #: integral of the d-current error (not in the paper): removes the steady offset the
    #: continuous-time law leaves at longer periods (it grows as the period squared)
    k_id0: float = 0.0
    singular_margin: float = 0.1


class PmsmIolLaw:
    """One control step: measured (omega_e, i_d, i_q) and references -> (v_d, v_q)."""

    def __init__(self, model: PmsmParams, gains: IolGains, v_max: float, dt: float) -> None:
        self.gains = gains
        self.v_max = v_max
        self.dt = dt
        self.set_model(model)
        self.reset()

    def set_model(self, model: PmsmParams) -> None:
        """The controller's model; r_s and psi_m may then follow estimates (set_estimates)."""
        self.model = model
        self._a = 1.5 * model.n_p * model.n_p / model.j
        self.r_s = model.r_s
        self.psi_m = model.psi_m

    def set_estimates(self, r_s: float, psi_m: float) -> None:
        """Use estimated r_s and psi_m in the linearizing input (eq. 6) from the next step."""
        self.r_s = r_s
        self.psi_m = psi_m

    def reset(self) -> None:
        self.integral = 0.0
        self.integral_d = 0.0
        self.saturated = False
        self.y2 = 0.0
        self.y1m: float | None = None  # reference model (eq. 11), started at the first sample
        self.y2m = 0.0
        self.y3m = 0.0
        self.model_error = (0.0, 0.0, 0.0)

    def update(
        self,
        omega_e: float,
        i_d: float,
        i_q: float,
        w_ref: tuple[float, float, float],
        i_d_ref: float,
        t_load_hat: float = 0.0,
        dt_load_hat: float = 0.0,
        current_map: CurrentMap | None = None,
    ) -> tuple[float, float]:
        """``current_map``: the sampled plant's one-period map of the currents. Given, the
        linearizing input makes the currents' mean rates over the coming period (their
        change on that map, over dt) what the outer laws ask, instead of their rates at
        the sample: the same law as dt goes to 0, without the bias a long period leaves."""
        m, g, a = self.model, self.gains, self._a
        r_s, psi_m = self.r_s, self.psi_m
        dl = m.l_d - m.l_q
        flux, y2 = self.acceleration(omega_e, i_d, i_q, t_load_hat)
        self.y2 = y2
        if self.y1m is None:
            self.y1m, self.y2m, self.y3m = omega_e, y2, i_d
        e_w = omega_e - w_ref[0]
        u1 = -g.k_w1 * e_w - g.k_w2 * (y2 - w_ref[1]) + w_ref[2] - g.k_w0 * self.integral
        u2 = -g.k_id * (i_d - i_d_ref) - g.k_id0 * self.integral_d
        e_model = omega_e - self.y1m
        self.model_error = (e_model, y2 - self.y2m, i_d - self.y3m)
        self._advance_model(w_ref, i_d_ref)
        if current_map is None:
            f3 = (-r_s * i_d + omega_e * m.l_q * i_q) / m.l_d
            f2 = (
                a * (flux * (-r_s * i_q - omega_e * (m.l_d * i_d + psi_m)) / m.l_q
                     + dl * i_q * (-r_s * i_d + omega_e * m.l_q * i_q) / m.l_d)
                - (m.b / m.j) * y2
                - (m.n_p / m.j) * dt_load_hat
            )
            v_d = m.l_d * (u2 - f3)
            alpha_q = a * flux / m.l_q
            alpha_d = a * dl * i_q / m.l_d
            v_q = (u1 - f2 - alpha_d * v_d) / alpha_q
        else:
            v_d, v_q = self._sampled_input(current_map, i_d, i_q, flux, u1, u2, y2,
                                           dt_load_hat)
        mag = math.hypot(v_d, v_q)
        self.saturated = mag > self.v_max
        if self.saturated:
            k = self.v_max / mag
            v_d *= k
            v_q *= k
        else:
            self.integral += e_model * self.dt
            self.integral_d += (i_d - i_d_ref) * self.dt
        return v_d, v_q

    def acceleration(self, omega_e: float, i_d: float, i_q: float,
                     t_load_hat: float) -> tuple[float, float]:
        """(flux, y2): the flux term of the torque, kept off the singularity of eq. 8, and
        y2 = d omega_e / dt on the controller's model with the estimated load."""
        m = self.model
        flux = self.psi_m + (m.l_d - m.l_q) * i_d
        floor = self.gains.singular_margin * abs(self.psi_m)
        if abs(flux) < floor:
            flux = math.copysign(floor, flux if flux else 1.0)
        return flux, self._a * flux * i_q - (m.n_p / m.j) * t_load_hat - (m.b / m.j) * omega_e

    def _sampled_input(self, cm: CurrentMap, i_d: float, i_q: float, flux: float, u1: float,
                       u2: float, y2: float, dt_load_hat: float) -> tuple[float, float]:
        """Eqs. 6-7 with the rates over the period: rate(v) = r0 + N v, N = M / dt, from
        i(k+1) = Phi i + M v + c. Two linear equations in (v_d, v_q):

            rate_d(v) = u2
            a (flux rate_q(v) + dL i_q rate_d(v)) - (b/j) y2 - (n_p/j) dT_L_hat = u1
        """
        m, dt, a = self.model, self.dt, self._a
        dl = m.l_d - m.l_q
        nxt = cm.apply(i_d, i_q, 0.0, 0.0)
        r0d, r0q = (nxt[0] - i_d) / dt, (nxt[1] - i_q) / dt
        ndd, ndq, nqd, nqq = (x / dt for x in cm.m)
        # row 1: (ndd, ndq) v = u2 - r0d; row 2: (g1, g2) v = rhs2
        g1 = a * (flux * nqd + dl * i_q * ndd)
        g2 = a * (flux * nqq + dl * i_q * ndq)
        rhs1 = u2 - r0d
        rhs2 = (u1 + (m.b / m.j) * y2 + (m.n_p / m.j) * dt_load_hat
                - a * (flux * r0q + dl * i_q * r0d))
        det = ndd * g2 - ndq * g1  # the sampled decoupling matrix; flux's floor keeps it off 0
        return (rhs1 * g2 - ndq * rhs2) / det, (ndd * rhs2 - g1 * rhs1) / det

    def _advance_model(self, w_ref: tuple[float, float, float], i_d_ref: float) -> None:
        """One explicit step of the reference model (eq. 11): the linear dynamics specified
        for the outputs, driven by the same references."""
        g, dt, y1m = self.gains, self.dt, self.y1m
        assert y1m is not None
        d2 = -g.k_w1 * (y1m - w_ref[0]) - g.k_w2 * (self.y2m - w_ref[1]) + w_ref[2]
        self.y1m = y1m + dt * self.y2m
        self.y2m += dt * d2
        self.y3m += dt * (-g.k_id * (self.y3m - i_d_ref))

    @property
    def model_output(self) -> tuple[float, float, float]:
        return (self.y1m or 0.0, self.y2m, self.y3m)
