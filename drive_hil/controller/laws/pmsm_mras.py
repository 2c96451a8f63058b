"""Parameter and load estimation for the PMSM (seed 001, eqs. 11-21).

Two stages, neither knows the bus:

* :class:`MrasLoadEstimator`, eqs. 11-15. With the reference model y_M of eq. 11 and
  y~ = y - y_M, the linearized plant (eq. 9) gives the error dynamics (eq. 12)

      dy~/dt = A_M y~ + b (T_L - T_L_hat),   A_M = [[0, 1, 0], [-k_w1, -k_w2, 0], [0, 0, -k_id]],
                                             b = (L_d h1, 0, 0) = (-n_p/j, 0, 0)

  (the paper writes -W with W = -b dT_L). P solves A_M' P + P A_M = -Q (eq. 14), solved
  numerically, and the hyperstable adaptation (eq. 15) is the PI law
  T_L_hat = (k_tp + k_ti/s) (v' b) with v = P y~. The sign follows from the Lyapunov function
  y~' P y~ + (T_L - T_L_hat)^2 / k_ti: its derivative is -y~' Q y~.

* :class:`FluxResistanceEstimator`, eqs. 17-21: a current observer in the rotor frame,

      d i_hat/dt = A_hat i_hat + B v + f_hat + G (i_hat - i)

  with the plant's own coupling terms (di_q: -omega l_d i_d / l_q, di_d: +omega l_q i_q / l_d;
  the paper's printed A mixes the inductances up), and G chosen to cancel that coupling and
  add -g on the diagonal, so that A + G = diag(-r/l_q - g, -r/l_d - g) is stable at every speed.
  With e = i - i_hat the error equation is de/dt = (A + G) e - W, W = -dA i_hat - df, and the
  Lyapunov function e'e + dR^2/k_ri + dpsi^2/k_fi gives the PI laws of eqs. 20-21:

      psi_hat = -(k_fp + k_fi/s) (-(e_q omega_e / l_q))
      r_hat   = -(k_rp + k_ri/s) (-(e_q i_hat_q / l_q + e_d i_hat_d / l_d))

  (the inner signs written out: the paper folds them into e). Resistance needs current in
  the windings, the flux linkage needs speed: seed 001 commands i_d* = 1 A for that reason.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from drive_hil.controller.laws.pmsm_sampled import CurrentMap


def error_matrix(k_w1: float, k_w2: float, k_id: float) -> np.ndarray:
    """A_M of eq. 12."""
    return np.array([[0.0, 1.0, 0.0], [-k_w1, -k_w2, 0.0], [0.0, 0.0, -k_id]])


def lyapunov_p(a_m: np.ndarray, q: np.ndarray | None = None) -> np.ndarray:
    """P with A_M' P + P A_M = -Q (eq. 14); Q = I as in the seed."""
    n = a_m.shape[0]
    qq = np.eye(n) if q is None else q
    # vec(A' P + P A) = (I kron A' + A' kron I) vec(P), vec stacking columns: a 9x9 solve
    # for the 3x3 A_M (a whole scipy import for one Bartels-Stewart solve is not worth it)
    m = np.kron(np.eye(n), a_m.T) + np.kron(a_m.T, np.eye(n))
    p = np.linalg.solve(m, -np.asarray(qq, dtype=float).reshape(-1, order="F"))
    p = p.reshape(n, n, order="F")
    return (p + p.T) / 2  # symmetric to the last bit, as the estimator's P b assumes


@dataclass(frozen=True)
class MrasGains:
    """PI gains of eq. 15. The seed's printed values are garbled; these place the poles of
    the load-error dynamics at -291 +- 318j and -129 1/s with the seed's k_w1 = 1e4,
    k_w2 = 140, k_id = 1000 (tests/test_pmsm_adaptive.py computes them)."""

    k_tp: float = 1.0e-6
    k_ti: float = 3.0e-4


class MrasLoadEstimator:
    def __init__(self, a_m: np.ndarray, n_p: int, j: float, gains: MrasGains,
                 t_load0: float = 0.0, q: np.ndarray | None = None) -> None:
        self.p = lyapunov_p(a_m, q)
        self.b = np.array([-n_p / j, 0.0, 0.0])
        # v' b = y~' P b: precompute P b once (P symmetric)
        self.pb = tuple(float(x) for x in self.p @ self.b)
        self.gains = gains
        self.t_load0 = t_load0
        self.diverged = 0
        self.reset()

    def reset(self) -> None:
        self.integral = self.t_load0
        self.value = self.t_load0
        self.rate = 0.0

    def update(self, e1: float, e2: float, e3: float, dt: float) -> float:
        pb = self.pb
        s = e1 * pb[0] + e2 * pb[1] + e3 * pb[2]
        self.integral += self.gains.k_ti * s * dt
        new = self.integral + self.gains.k_tp * s
        if not math.isfinite(new):
            self.diverged += 1
            self.reset()
            return self.value
        self.rate = (new - self.value) / dt
        self.value = new
        return new


@dataclass(frozen=True)
class ObserverGains:
    """Observer pole shift g [1/s] and the PI gains of eqs. 20-21, sized from the adaptation
    loops linearized at 600 rpm, i_d = 1 A: e'' + (g + r/l) e' + k (omega/l_q)^2 e = 0 for the
    flux (poles -2127, -104 1/s), the same with (i_d/l_d)^2 for the resistance (-2426, -39)."""

    g: float = 2000.0
    k_fp: float = 0.0
    k_fi: float = 7.5e-5
    k_rp: float = 0.0
    k_ri: float = 0.5


class FluxResistanceEstimator:
    """Current observer with PI adaptation of r_s and psi_m (eqs. 17-21)."""

    def __init__(self, l_d: float, l_q: float, gains: ObserverGains, r0: float, psi0: float,
                 estimate_flux: bool = True, estimate_resistance: bool = True) -> None:
        self.l_d, self.l_q = l_d, l_q
        self.gains = gains
        self.r0, self.psi0 = r0, psi0
        self.estimate_flux = estimate_flux
        self.estimate_resistance = estimate_resistance
        self.diverged = 0
        self.reset()

    def reset(self) -> None:
        """Back to the initial estimates (also after a divergence, counted in ``diverged``)."""
        self.i_q_hat: float | None = None
        self.i_d_hat = 0.0
        self.r_int, self.psi_int = self.r0, self.psi0
        self.r_hat, self.psi_hat = self.r0, self.psi0

    def update(self, i_q: float, i_d: float, v_q: float, v_d: float, omega_e: float,
               dt: float, current_map: CurrentMap | None = None) -> tuple[float, float]:
        """Advance one period: measured currents at its start, the voltage held over it.
        ``current_map`` (the sampled plant's, drive_hil.controller.laws.pmsm_sampled):
        given, the observer predicts the next sample on it and lets its error decay by
        exp((A + G) dt), instead of an Euler step of eq. 18, whose R_s bias grows as the
        period squared."""
        if self.i_q_hat is None:
            self.i_q_hat, self.i_d_hat = i_q, i_d
        g, l_d, l_q = self.gains, self.l_d, self.l_q
        iqh, idh = self.i_q_hat, self.i_d_hat
        e_q, e_d = i_q - iqh, i_d - idh
        r, psi = self.r_hat, self.psi_hat
        # adaptation on the observer error (eqs. 20-21), integral parts first
        s_psi = e_q * omega_e / l_q
        s_r = e_q * iqh / l_q + e_d * idh / l_d
        if self.estimate_flux:
            self.psi_int -= g.k_fi * s_psi * dt
            self.psi_hat = self.psi_int - g.k_fp * s_psi
        if self.estimate_resistance:
            self.r_int -= g.k_ri * s_r * dt
            self.r_hat = self.r_int - g.k_rp * s_r
        if current_map is not None:
            # the model's next sample from the measured one, plus the observer's error
            # decayed by A + G = diag(-r/l_q - g, -r/l_d - g)
            pd, pq = current_map.apply(i_d, i_q, v_d, v_q)
            self.i_q_hat = pq - math.exp(-(self.r_hat / l_q + g.g) * dt) * e_q
            self.i_d_hat = pd - math.exp(-(self.r_hat / l_d + g.g) * dt) * e_d
            return self._checked()
        # observer (eq. 18) with A + G = diag(-r/l_q - g, -r/l_d - g) on the error, its stiff
        # diagonal taken implicitly (backward Euler): stable at any control period
        aq = r / l_q + g.g
        ad = r / l_d + g.g
        fq = (v_q - omega_e * (l_d * i_d + psi)) / l_q + g.g * i_q
        fd = (v_d + omega_e * l_q * i_q) / l_d + g.g * i_d
        self.i_q_hat = (iqh + dt * fq) / (1.0 + dt * aq)
        self.i_d_hat = (idh + dt * fd) / (1.0 + dt * ad)
        return self._checked()

    def _checked(self) -> tuple[float, float]:
        if not (math.isfinite(self.r_hat) and math.isfinite(self.psi_hat)):
            self.diverged += 1
            self.reset()
        return self.r_hat, self.psi_hat
