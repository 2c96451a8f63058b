"""Adaptive feedback linearization of the SRM (seed 000, sections 3.5-3.6): the regressor,
the five parameter update laws, and the control law of eqs. 35-37.

Parameterized controller model (seed 000, section 3.2), per phase j with
c = cos theta_j, s = sin theta_j:

    dI_j/dt = P_f' f_j + P_g' g_j u_j,   domega/dt = alpha = P_w' f_w
    f_j = -[I, I c, I c^2, I c^3, n_r I s w, n_r I s c w, n_r I s c^2 w, n_r I s c^3 w]
    g_j = [1, c, c^2, c^3],  f_w = [n_r/2 sum_j I_j^2 s_j, -w]
    P_f = [r/c0, r c1/c0, r c1^2/c0, r c1^3/c0, c1, c1^2, c1^3, c1^4]
    P_g = [1/c0, c1/c0, c1^2/c0, c1^3/c0],  P_w = [c0 c1/J, B/J]

Derived here (the printed W1 has lost factors; tests/test_srm.py checks this against a finite
difference of alpha along a trajectory of the model):

    dalpha/dt = P1' W1 + P2' W2                                                    (eq. 20)
    P1 = [p_w1, p_w2, p_w1 P_f],   W1 = [n_r^2/2 w sum_j I_j^2 c_j,  -alpha,  n_r sum_j I_j s_j f_j]
    P2 = p_w1 P_g,                 W2 = n_r sum_j I_j s_j g_j u_j

Speed law (eq. 21): v_K = dalpha_d - K_a (alpha - alpha_d) - K_w e_w; error equation (eq. 23):
e'' + K_a e' + K_w e = P~' W with P~ = P - P_hat. Update laws (P_hat' = ...), Gamma, Lambda
and R(0) are ``gamma`` times diag(P_hat(0)^2) (relative rates):

1. ``lyapunov`` (eq. 24): Lambda (e' + K_b e) W, with 0 < K_b < K_a
2. ``gradient`` (eqs. 25-29): Gamma e_z xi, with xi = H(s) W, H = 1/(s^2 + K_a s + K_w) and
   the augmented error e_z = e + H(P_hat' W) - P_hat' xi (= P~' xi for constant P; the sign of
   the bracket in the OCR'd eq. 27 is reversed)
3. ``normalized_gradient`` (eq. 30): Gamma e_z xi / (1 + xi' Gamma xi) (the printed
   normalizer is garbled; normalized by the gain itself the step stays bounded)
4. ``least_squares`` (eqs. 31-32): R e_z xi / m^2,  R' = -R xi xi' R / m^2,  m^2 = 1 + xi' xi
5. ``ls_forgetting`` (eqs. 33-34): as 4 with R' = lambda R - R xi xi' R / m^2, trace(R)
   bounded by trace(R(0))

Where this implementation leaves the printed equations, and why (measured, docs/srm.md):

* eq. 23 holds only while eq. 35 is realized. The voltage limit and the current-mode start of a
  newly selected phase (eq. 35 is singular at I_K = 0) break it at every commutation. So the
  augmented error is computed as e_z = H(s) s^2 omega - P_hat' xi, with W built from the
  voltages really applied: with the law realized that equals e + H(P_hat' W) - P_hat' xi, and
  it stays P~' xi when the law saturates. The Lyapunov law uses e - H(deficit) for e, the
  deficit being what the law asked for and could not get (P_hat' W(applied) - v_K).
* The phases that are not selected (eqs. 36-39) are clipped to the bridge's limit before
  eq. 35 compensates them.
* The commutator's torque T_d is what the model produces now plus J_hat v_K / K_a, so the
  ramps follow the linearizing law (a separate speed PI would wind up against it).
* W of a control period is the mean of W at its two ends (with the held input).
* The filters start at rest while the plant starts under load: adaptation begins after
  ``settle_s``; e_z is clipped at ``outlier`` times its running rms (load steps).
* Reported physical parameters (r, c0, c1, J, B) come from :func:`project`, not from single
  elements of the over-parameterized 14-vector.

Every estimate is projected onto [0.2, 5] times its initial value (P_g' g_K divides in
eq. 35 and must keep its sign). alpha and e' come from the measured speed through a filtered
derivative (the encoder frame's speed, differentiated and low-passed at ``alpha_filter_hz``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from drive_hil.controller.laws.srm import phase_current, shares
from drive_hil.models.srm import PHASE_SHIFT, SrmModel

LAWS = ("lyapunov", "gradient", "normalized_gradient", "least_squares", "ls_forgetting")
N_PARAMS = 14


def true_parameters(m: SrmModel) -> np.ndarray:
    """P = [P1 (10), P2 (4)] of a controller model."""
    r, c0, c1 = m.r, m.c0, m.c1
    pf = [r / c0 * c1**k for k in range(4)] + [c1 ** (k + 1) for k in range(4)]
    pg = [c1**k / c0 for k in range(4)]
    pw1, pw2 = c0 * c1 / m.j, m.b / m.j
    return np.array([pw1, pw2, *(pw1 * v for v in pf), *(pw1 * v for v in pg)])


def physical(p: np.ndarray) -> dict[str, float]:
    """r, c0, c1, J, B recovered from a parameter vector (as published on the bus)."""
    pw1, pw2 = p[0], p[1]
    pf1 = p[2] / pw1
    pf5 = p[6] / pw1
    pg1 = p[10] / pw1
    c0 = 1.0 / pg1
    c1 = pf5
    j = c0 * c1 / pw1
    return {"r": pf1 / pg1, "c0": c0, "c1": c1, "J": j, "B": pw2 * j}


def project(p_hat: np.ndarray, info: np.ndarray, start: SrmModel, prior: SrmModel,
            noise: float, prior_sigma: float = 0.5, iterations: int = 8) -> SrmModel:
    """The machine (r, c0, c1, J, B) whose parameter vector best explains ``p_hat`` in the
    directions the run has excited: a maximum a-posteriori fit that minimizes

        (P(m) - p_hat)' M (P(m) - p_hat) / (noise^2 tau)  +  |log m - log prior|^2 / prior_sigma^2

    with M = integral(xi xi' dt) the information matrix, ``noise`` the prediction error's rms
    and tau = 0.025 s its correlation time (about 2 / K_alpha), and a log-normal prior of
    ``prior_sigma`` around the initial model: a direction the data hardly excites (B: friction
    is 0.3 N m against a 5 N m load) stays near the prior instead of following noise. Damped
    Gauss-Newton in the log-parameters, started from ``start``.

    Why: the 14-element vector over-parameterizes the 5 physical ones (powers of c1), and a
    single experiment excites only a few of its directions; reading r, c0, c1, J, B off single
    elements (:func:`physical`) reports the unexcited directions' drift."""
    scale = max(float(np.trace(info)), 1e-30) / N_PARAMS
    try:
        chol = np.linalg.cholesky(info + 1e-9 * scale * np.eye(N_PARAMS)).T
    except np.linalg.LinAlgError:
        return start
    chol /= max(noise, 1e-6) * math.sqrt(0.025)
    rho = 1.0 / prior_sigma
    log0 = np.log([prior.r, prior.c0, prior.c1, prior.j, max(prior.b, 1e-9)])

    def model(x: np.ndarray) -> SrmModel:
        r, c0, c1, j, b = np.exp(x)
        return SrmModel(start.n_r, float(r), float(c0), float(c1), float(j), float(b))

    def residual(x: np.ndarray) -> np.ndarray:
        return np.concatenate([chol @ (true_parameters(model(x)) - p_hat), rho * (x - log0)])

    x = np.log([start.r, start.c0, start.c1, start.j, max(start.b, 1e-9)])
    res = residual(x)
    damping = 1e-3
    for _ in range(iterations):
        jac = np.empty((res.size, 5))
        for k in range(5):
            dx = np.zeros(5)
            dx[k] = 1e-6
            jac[:, k] = (residual(x + dx) - res) / 1e-6
        jtj, jtr = jac.T @ jac, jac.T @ res
        step = np.linalg.solve(jtj + damping * np.diag(np.diag(jtj) + 1e-12), -jtr)
        trial = x + np.clip(step, -0.5, 0.5)
        trial_res = residual(trial)
        if float(trial_res @ trial_res) < float(res @ res):
            x, res, damping = trial, trial_res, damping * 0.3
        else:
            damping *= 10.0
    c1 = float(np.exp(x[2]))
    return model(x) if c1 < 1.0 else start


def phase_terms(theta: float, omega: float, i: tuple[float, float, float], n_r: int
                ) -> list[tuple[float, float, np.ndarray, np.ndarray]]:
    """Per phase: (I_j, s_j, f_j, g_j)."""
    out = []
    for k in range(3):
        th = n_r * theta - k * PHASE_SHIFT
        c, s = math.cos(th), math.sin(th)
        ij = i[k]
        cp = np.array([1.0, c, c * c, c * c * c])
        f = -np.concatenate([ij * cp, n_r * ij * s * omega * cp])
        out.append((ij, s, f, cp))
    return out


class StepTerms:
    """What W and the control law need of one sample, computed once: G (3 x 4, row j = g_j),
    a_j = n_r I_j s_j, and W1 (which does not depend on u). Then
    W2(u) = sum_j a_j u_j g_j, P_f' f_j = -I_j (G_j P_f[:4] + n_r s_j omega G_j P_f[4:])."""

    __slots__ = ("a", "g", "i", "n_r", "omega", "s", "w1")

    def __init__(self, theta: float, omega: float, alpha: float,
                 i: tuple[float, float, float], n_r: int) -> None:
        th = n_r * theta - np.array([0.0, PHASE_SHIFT, 2.0 * PHASE_SHIFT])
        c, s = np.cos(th), np.sin(th)
        cur = np.asarray(i, dtype=float)
        g = np.empty((3, 4))
        g[:, 0] = 1.0
        g[:, 1] = c
        g[:, 2] = c * c
        g[:, 3] = g[:, 2] * c
        self.g = g
        self.a = n_r * cur * s
        self.i, self.s, self.n_r, self.omega = cur, s, n_r, omega
        w1a = 0.5 * n_r * n_r * omega * float(cur * cur @ c)
        # n_r sum_j I_j s_j f_j, f_j = -[I_j g_j, n_r I_j s_j omega g_j]
        ai = self.a * cur
        w1f = -np.concatenate([ai @ self.g, (ai * n_r * s * omega) @ self.g])
        self.w1 = np.concatenate([[w1a, -alpha], w1f])

    def regressor(self, u: tuple[float, float, float] | np.ndarray) -> np.ndarray:
        return np.concatenate([self.w1, (self.a * np.asarray(u, dtype=float)) @ self.g])

    def drift(self, pf: np.ndarray) -> np.ndarray:
        """P_f' f_j for the three phases."""
        return -self.i * (self.g @ pf[:4] + self.n_r * self.s * self.omega * (self.g @ pf[4:]))


def regressor(theta: float, omega: float, alpha: float, i: tuple[float, float, float],
              u: tuple[float, float, float], n_r: int) -> np.ndarray:
    """W = [W1 (10), W2 (4)] of dalpha/dt = P' W."""
    return StepTerms(theta, omega, alpha, i, n_r).regressor(u)


def alpha_model(p: np.ndarray, theta: float, omega: float, i: tuple[float, float, float],
                n_r: int) -> float:
    """alpha = P_w' f_w (the model's acceleration)."""
    fw1 = 0.5 * n_r * sum(i[k] ** 2 * math.sin(n_r * theta - k * PHASE_SHIFT) for k in range(3))
    return float(p[0] * fw1 - p[1] * omega)


class _Filter:
    """H(s) = 1 / (s^2 + K_a s + K_w) on a vector: value x and derivative dx, semi-implicit
    Euler (stable for the control period at these gains)."""

    def __init__(self, g: AdaptiveGains, n: int) -> None:
        self.k_a, self.k_w = g.k_a, g.k_w
        self.x = np.zeros(n)
        self.dx = np.zeros(n)

    def step(self, u: np.ndarray, dt: float) -> None:
        self.dx = self.dx + dt * (u - self.k_a * self.dx - self.k_w * self.x)
        self.x = self.x + dt * self.dx


class _ScalarFilter:
    """:class:`_Filter` on one signal, in floats (no array overhead per step)."""

    def __init__(self, g: AdaptiveGains) -> None:
        self.k_a, self.k_w = g.k_a, g.k_w
        self.x = 0.0
        self.dx = 0.0

    def step(self, u: float, dt: float) -> None:
        self.dx += dt * (u - self.k_a * self.dx - self.k_w * self.x)
        self.x += dt * self.dx


@dataclass(frozen=True)
class AdaptiveGains:
    k_a: float = 80.0  # K_alpha
    k_w: float = 1600.0  # K_omega
    k_b: float = 20.0  # K_beta (Lyapunov law), 0 < K_b < K_a
    k_e0: float = 0.0  # integral of e_w in the speed law (not in the seed), < K_a K_w
    gamma: float = 1e-6  # Lambda or Gamma (scalar x I), or R(0) for least squares
    forgetting: float = 0.5  # lambda of eq. 34 [1/s]
    k_i: float = 2000.0  # current gain of the non-selected phases (eqs. 36-39)
    i_min: float = 1.0  # below this the selected phase is brought up by current control
    i_max: float = 60.0
    alpha_filter_hz: float = 200.0
    #: refresh the physical estimates (r, c0, c1, J, B) every this many steps (see project)
    project_every: int = 100
    #: the filters start at rest while the plant starts under load (alpha(0) = -T_L / J):
    #: adapt once their start-up transient (four time constants of H) has decayed
    settle_s: float = 0.1
    #: e_z is clipped at this many times its running rms (time constant outlier_tau_s)
    outlier: float = 3.0
    outlier_tau_s: float = 0.05


class SrmAdaptive:
    """One control step: measured angle, speed and currents -> phase voltages, and the
    parameter update. ``law`` is one of :data:`LAWS`."""

    def __init__(self, model: SrmModel, law: str, gains: AdaptiveGains, commutator: str,
                 overlap_deg: float, v_max: float, dt: float,
                 p0: np.ndarray | None = None) -> None:
        if law not in LAWS:
            raise ValueError(f"unknown update law {law!r}")
        self.m, self.law, self.g = model, law, gains
        self.commutator, self.overlap = commutator, math.radians(overlap_deg)
        self.v_max, self.dt = v_max, dt
        self.p0 = true_parameters(model) if p0 is None else np.asarray(p0, dtype=float)
        self.lo = 0.2 * np.abs(self.p0)
        self.hi = 5.0 * np.abs(self.p0)
        self.reset()

    def j_hat(self) -> float:
        return self.fitted.j

    def reset(self) -> None:
        self.p = self.p0.copy()
        # gains per parameter, scaled by its initial size: gamma is a relative rate
        self.scale = self.p0 * self.p0
        self.cov = np.diag(self.scale) * self.g.gamma
        self.cov0_trace = float(np.trace(self.cov))
        self.xi = _Filter(self.g, N_PARAMS)  # xi = H(s) W
        self.speed_f = _ScalarFilter(self.g)  # H(s) omega, for H(s) s^2 omega
        self.deficit = _ScalarFilter(self.g)  # H(s) (P_hat' W(u applied) - v_hat_K)
        self.w_prev: float | None = None
        self.alpha = 0.0
        self.t_d = 0.0
        self.integral = 0.0
        self.prev: tuple[np.ndarray, float, float, float, tuple[float, float, float]] | None = None
        self.ez_ms = 0.0  # running mean square of e_z
        self._info = np.zeros((N_PARAMS, N_PARAMS))  # integral of xi xi' dt (see info)
        self._xi_rows: list[np.ndarray] = []
        self.fitted = self.m  # physical estimates: project(p, info), every project_every
        self.updates = 0
        self.linearized = 0  # steps where eq. 35 ran unsaturated
        self.steps = 0

    def model_torque(self, terms: StepTerms) -> float:
        """T_e of the estimated model from the measured currents: J_hat P_hat_w1 f_w1, with
        f_w1 = n_r / 2 sum_j I_j^2 s_j."""
        return self.j_hat() * float(self.p[0]) * 0.5 * float(terms.a @ terms.i)

    # ------------------------------------------------------------------ control step
    def update(self, theta: float, omega: float, i: tuple[float, float, float],
               w_ref: tuple[float, float, float]) -> tuple[float, float, float]:
        m, g, dt = self.m, self.g, self.dt
        self.steps += 1
        # measured acceleration: differentiated speed, first-order low pass
        if self.w_prev is not None:
            a = 1.0 - math.exp(-2.0 * math.pi * g.alpha_filter_hz * dt)
            self.alpha += a * ((omega - self.w_prev) / dt - self.alpha)
        self.w_prev = omega
        terms = StepTerms(theta, omega, self.alpha, i, m.n_r)
        # adapt with the regressor of the last step (its input u is known now)
        if self.prev is not None:
            w0, e0, de0, deficit0, u0 = self.prev
            # the period's regressor: the mean of its ends, the held input at both (W moves
            # by several percent within a period near commutation)
            self._adapt(0.5 * (w0 + terms.regressor(u0)), e0, de0, deficit0, omega)
        e = omega - w_ref[0]
        de = self.alpha - w_ref[1]
        v_k = w_ref[2] - g.k_a * de - g.k_w * e  # eq. 21
        # the integral term is added after v_K: for the update laws it is part of the
        # deficit below, so eq. 23 (in K_a, K_w) still describes e - H(deficit)
        self.integral += e * dt
        v_cmd = v_k - g.k_e0 * self.integral
        # The torque the commutator shares out (eqs. 10-14, 38-39): what the model produces
        # now plus what v_K asks for over the next 1/K_a. It follows the linearizing law
        # instead of a separate speed PI that would wind up against it.
        t_d = self.model_torque(terms) + self.j_hat() * v_cmd / g.k_a
        self.t_d = t_d
        s, ds = shares(theta, t_d, m, self.commutator, self.overlap)
        sel = max(range(3), key=lambda k: s[k])
        pw1 = float(self.p[0])
        drift = (terms.drift(self.p[2:10] / pw1)).tolist()
        gain = (terms.g @ self.p[10:14] / pw1).tolist()  # P_g' g_j
        cur = (i[0], i[1], i[2])
        u = [0.0, 0.0, 0.0]
        for k in range(3):
            if k == sel:
                continue
            th = m.n_r * theta - k * PHASE_SHIFT
            dl = abs(m.dl(th))
            i_ref = (min(phase_current(s[k], t_d, dl), g.i_max) if s[k] > 0 and dl > 1e-6
                     else 0.0)
            di_ref = i_ref * 0.5 * ds[k] / s[k] if s[k] > 1e-9 else 0.0
            v = di_ref * omega - g.k_i * (cur[k] - i_ref)  # eqs. 38-39 (eq. 9 when no ramp)
            u[k] = (v - drift[k]) / max(gain[k], 1e-9)  # eqs. 36-37
            # eq. 35 must compensate what these phases will really get
            u[k] = max(-self.v_max, min(self.v_max, u[k]))
        ij = cur[sel]
        denom = float(terms.a[sel]) * gain[sel] * pw1  # n_r P2' g_K I_K sin theta_K
        linearized = not (abs(denom) < 1e-9 or ij < g.i_min)
        if not linearized:
            # no current in the selected phase yet: the linearization is singular (A(x), eq.
            # 18); bring it up with the current law toward its share of T_d
            th = m.n_r * theta - sel * PHASE_SHIFT
            dl = abs(m.dl(th))
            i_ref = min(phase_current(s[sel], t_d, dl), g.i_max) if dl > 1e-6 else 0.0
            v = -g.k_i * (ij - i_ref)
            u[sel] = (v - drift[sel]) / max(gain[sel], 1e-9)
        else:
            others = (0.0 if sel == 0 else u[0], 0.0 if sel == 1 else u[1],
                      0.0 if sel == 2 else u[2])
            w_partial = terms.regressor(others)
            u[sel] = (v_cmd - float(self.p @ w_partial)) / denom  # eq. 35
        clipped = [max(-self.v_max, min(self.v_max, x)) for x in u]
        if linearized and clipped == u:
            self.linearized += 1
        applied = (clipped[0], clipped[1], clipped[2])
        w = terms.regressor(applied)
        # what the law could not realize (voltage limit, current-mode fallback): the part of
        # the tracking error that P~ does not explain (eq. 23 holds for e - H(deficit))
        deficit = float(self.p @ w) - v_k
        self.prev = (w, e, de, deficit, applied)
        return applied

    # ------------------------------------------------------------------ update laws
    def _adapt(self, w: np.ndarray, e: float, de: float, deficit: float, omega: float) -> None:
        """One update with the regressor W of the step just applied. The tracking errors of
        eq. 23 are taken net of the law's unrealized part (H(deficit)), and the augmented
        error of eq. 27 is computed as e_z = H(s) s^2 omega - P_hat' xi: with the law applied
        exactly that is e + H(P_hat' W) - P_hat' xi, and it stays P~' xi when the law
        saturates or falls back to current control."""
        g, dt = self.g, self.dt
        self.deficit.step(deficit, dt)
        self.xi.step(w, dt)
        self.speed_f.step(omega, dt)
        y = omega - g.k_a * self.speed_f.dx - g.k_w * self.speed_f.x
        ez = y - float(self.p @ self.xi.x)
        # bounded influence: a load step (not in the model, an impulse in dalpha/dt) drives
        # e_z far past its running rms; clip there so one such event cannot throw P_hat away
        bound = g.outlier * math.sqrt(self.ez_ms) if self.ez_ms > 0.0 else abs(ez)
        self.ez_ms += min(1.0, dt / g.outlier_tau_s) * (ez * ez - self.ez_ms)
        ez = max(-bound, min(bound, ez))
        if self.steps * dt < g.settle_s:
            return
        if self.law == "lyapunov":
            e_p = e - self.deficit.x
            de_p = de - self.deficit.dx
            dp = g.gamma * self.scale * (de_p + g.k_b * e_p) * w
        else:
            xi = self.xi.x
            norm = 1.0 + float(xi @ xi)  # as printed: m^2 = 1 + xi' xi
            if self.law == "gradient":
                dp = g.gamma * self.scale * ez * xi
            elif self.law == "normalized_gradient":
                gx = g.gamma * self.scale * xi
                dp = ez * gx / (1.0 + float(xi @ gx))
            else:
                # R' = lambda R - R xi xi' R / m^2 over one step, exactly in information form
                # (R^-1 gains xi xi' dt / m^2; Sherman-Morrison), so that a large R(0) cannot
                # make the explicit step unstable; the a-posteriori gain R(t + dt) xi
                if self.law == "ls_forgetting":
                    self.cov *= math.exp(g.forgetting * dt)
                    # bounded: without excitation forgetting would grow R without end
                    limit = self.cov0_trace / float(np.trace(self.cov))
                    if limit < 1.0:
                        self.cov *= limit
                rx = self.cov @ xi
                self.cov -= np.outer(rx, rx) * (dt / (norm + dt * float(xi @ rx)))
                dp = ez * (self.cov @ xi) / norm
        self.p = np.clip(self.p + dt * dp, self.lo, self.hi)
        self._xi_rows.append(self.xi.x)  # xi.x is a fresh array each step
        self.updates += 1
        if self.updates % g.project_every == 0:
            self._fold_info()
            self.fitted = project(self.p, self.info, self.fitted, self.m,
                                  math.sqrt(self.ez_ms))

    def _fold_info(self) -> None:
        """info += dt sum xi xi' over the buffered steps (one matrix product per batch)."""
        if self._xi_rows:
            rows = np.asarray(self._xi_rows)
            self._info += self.dt * (rows.T @ rows)
            self._xi_rows.clear()

    @property
    def info(self) -> np.ndarray:
        """The information matrix integral(xi xi' dt) so far."""
        self._fold_info()
        return self._info

    @property
    def estimates(self) -> dict[str, float]:
        f = self.fitted
        return {"r": f.r, "c0": f.c0, "c1": f.c1, "J": f.j, "B": f.b}
