"""The PMSM behind a two-level bridge with all six switches open: only the freewheeling
diodes conduct (the safe state ``plant.safe_state = "open"``, as dbc/drive.dbc's
OutputEnable = 0 says).

The machine is seed 001's (:mod:`drive_hil.emulator.plant.pmsm`); the bridge sets each phase's
terminal voltage against the DC link's negative rail:

- a phase carrying a positive current (into the winding) conducts through its lower diode:
  terminal 0;
- a negative current conducts through its upper diode into the DC link: terminal v_dc;
- a phase at zero current is blocked while the voltage that keeps it at zero lies within
  0..v_dc. Its terminal floats to that voltage (the star point floats too), and the phase
  stays at zero: discontinuous conduction. When that voltage leaves 0..v_dc, the diode it
  reaches conducts and the current leaves zero.

With all three currents at zero the bridge blocks while the line-to-line back-EMF stays
within v_dc. Above it the two phases with the highest and lowest back-EMF conduct into the DC
link and the machine brakes (rectification).

Each phase's mode (+1, -1 or 0, blocked) is held over an RK4 substep, as the diodes are part
of the model that every stage sees. A blocked phase's floating terminal is solved in each
stage, so that its current's derivative is zero. A conducting current that crosses zero inside
a substep is located (regula falsi on the substep's length) and set to zero there, and the
rest of the substep runs in the new mode. No current that the diodes cannot carry ever appears
in a step, and the energy balance holds to the integrator's accuracy (tests/test_pmsm_bridge).
The compiled engine has the same model, operation for operation (``_rtengine.c``).
"""

from __future__ import annotations

import math
from collections.abc import Callable

from drive_hil.emulator.plant.events import illinois
from drive_hil.emulator.plant.mechanics import PassiveLoad
from drive_hil.models.pmsm import PmsmParams
from drive_hil.models.transforms import dq_to_abc

#: the phases' axes in the stationary frame; amplitude-invariant Clarke of the terminal
#: voltages: u_alpha_beta = 2/3 sum_k v_k e_k (the zero sequence drives no current)
SQRT3_2 = 0.8660254037844386
EX = (1.0, -0.5, -0.5)
EY = (0.0, SQRT3_2, -SQRT3_2)
TWO_THIRDS = 2.0 / 3.0
#: a phase current below this [A] is at zero (what a projection onto zero leaves is ~1e-15)
ZERO_A = 1e-9
#: a current's zero crossing is located to this [A]
CROSSING_A = 1e-12
#: and a terminal voltage's or the back-EMF's reaching a rail, to this [V]
CROSSING_V = 1e-9
#: and a speed's reaching zero [rad/s], or a stuck rotor's breaking away [N m]
CROSSING_M = 1e-12
#: zero crossings located within one substep, at most (then the substep ends as it is)
MAX_EVENTS = 8
#: regula-falsi iterations per crossing, at most
MAX_ITER = 60

State = tuple[float, float, float, float]
Modes = list[int]


class _Machine:
    """Seed 001's machine constants bound once, the bridge's DC link, and a passive load on
    the shaft (:mod:`drive_hil.emulator.plant.mechanics`) or None."""

    __slots__ = ("b", "dl", "ij", "ild", "ilq", "kt", "l_d", "l_q", "load", "n_p", "psi",
                 "r_s", "v_dc")

    def __init__(self, p: PmsmParams, v_dc: float, load: PassiveLoad | None = None) -> None:
        self.load = load
        self.n_p, self.r_s, self.l_d, self.l_q = float(p.n_p), p.r_s, p.l_d, p.l_q
        self.psi, self.b = p.psi_m, p.b
        self.ild, self.ilq, self.ij = 1.0 / p.l_d, 1.0 / p.l_q, 1.0 / p.j
        self.kt, self.dl = 1.5 * float(p.n_p), p.l_d - p.l_q
        self.v_dc = v_dc


def _derivative(m: _Machine, i_d: float, i_q: float, w: float, th: float, tl: float,
                modes: Modes) -> tuple[float, float, float, float, float]:
    """(di_d, di_q, domega, u_d, u_q) with the phases' modes held."""
    te = m.n_p * th
    c = math.cos(te)
    s = math.sin(te)
    we = m.n_p * w
    v_dc = m.v_dc
    sum_x = 0.0
    sum_y = 0.0
    free = -1
    nfree = 0
    for k in range(3):
        if modes[k] == 0:
            nfree += 1
            free = k
        elif modes[k] < 0:  # the upper diode: terminal at v_dc
            sum_x += v_dc * EX[k]
            sum_y += v_dc * EY[k]
    if nfree == 3:  # every phase at zero and blocked (a located event ends it)
        return 0.0, 0.0, _dw(m, i_d, i_q, w, tl, modes), 0.0, we * m.psi
    ua = TWO_THIRDS * sum_x
    ub = TWO_THIRDS * sum_y
    u_d = ua * c + ub * s
    u_q = ub * c - ua * s
    di_d = (u_d - m.r_s * i_d + we * m.l_q * i_q) * m.ild
    di_q = (u_q - m.r_s * i_q - we * (m.l_d * i_d + m.psi)) * m.ilq
    if nfree == 1:
        # the blocked phase's terminal: the voltage that holds its current, g . i_dq
        g_d = EX[free] * c + EY[free] * s
        g_q = EY[free] * c - EX[free] * s
        # held within 0..v_dc by the mode's events: beyond, a diode conducts
        v = _hold_voltage(m, g_d, g_q, di_d, di_q, we, i_d, i_q)
        du_d = TWO_THIRDS * v * g_d
        du_q = TWO_THIRDS * v * g_q
        u_d += du_d
        u_q += du_q
        di_d += du_d * m.ild
        di_q += du_q * m.ilq
    return di_d, di_q, _dw(m, i_d, i_q, w, tl, modes), u_d, u_q


def _dw(m: _Machine, i_d: float, i_q: float, w: float, tl: float, modes: Modes) -> float:
    """domega/dt: the machine's torque against the load (and the passive load in the
    mechanical mode modes[3]: +1, -1, or 0 stuck)."""
    if m.load is None:
        return (m.kt * (m.psi + m.dl * i_d) * i_q - tl - m.b * w) * m.ij
    if modes[3] == 0:
        return 0.0
    return (m.kt * (m.psi + m.dl * i_d) * i_q - tl - m.load.torque(w, modes[3])
            - m.b * w) * m.ij


def _drive_torque(m: _Machine, x: State, tl: float) -> float:
    """The machine's torque minus the active load and its own friction, at x."""
    return m.kt * (m.psi + m.dl * x[0]) * x[1] - tl - m.b * x[2]


def _mechanical_mode(m: _Machine, x: State, tl: float) -> int:
    if x[2] > 0.0:
        return 1
    if x[2] < 0.0:
        return -1
    t = _drive_torque(m, x, tl)
    assert m.load is not None
    if abs(t) <= m.load.coulomb_nm:
        return 0
    return 1 if t > 0.0 else -1


def _hold_voltage(m: _Machine, g_d: float, g_q: float, di_d: float, di_q: float, we: float,
                  i_d: float, i_q: float) -> float:
    """The terminal voltage of the blocked phase (axis g in the rotor frame) that keeps
    d/dt (g . i_dq) at zero, given the derivative with that terminal at 0."""
    a = g_d * di_d + g_q * di_q + we * (g_q * i_d - g_d * i_q)
    return -a / (TWO_THIRDS * (g_d * g_d * m.ild + g_q * g_q * m.ilq))


def _emf_spread(m: _Machine, w: float, th: float) -> tuple[float, int, int]:
    """With every current at zero: the line-to-line back-EMF between the phases of the
    highest and the lowest back-EMF, and those phases."""
    te = m.n_p * th
    we = m.n_p * w
    ea = -we * m.psi * math.sin(te)
    eb = we * m.psi * math.cos(te)
    e0 = ea
    e1 = EX[1] * ea + EY[1] * eb
    e2 = EX[2] * ea + EY[2] * eb
    kmax = 0 if e0 >= e1 and e0 >= e2 else (1 if e1 >= e2 else 2)
    kmin = 0 if e0 < e1 and e0 < e2 else (1 if e1 < e2 else 2)
    emax = e0 if kmax == 0 else (e1 if kmax == 1 else e2)
    emin = e0 if kmin == 0 else (e1 if kmin == 1 else e2)
    return emax - emin, kmax, kmin


def _free_voltage(m: _Machine, x: State, modes: Modes, free: int) -> float:
    """The terminal voltage that holds the blocked phase ``free`` at zero, at state x."""
    i_d, i_q, w, th = x
    te = m.n_p * th
    c = math.cos(te)
    s = math.sin(te)
    g_d = EX[free] * c + EY[free] * s
    g_q = EY[free] * c - EX[free] * s
    v_dc = m.v_dc
    sum_x = 0.0
    sum_y = 0.0
    for k in range(3):
        if modes[k] < 0:
            sum_x += v_dc * EX[k]
            sum_y += v_dc * EY[k]
    ua = TWO_THIRDS * sum_x
    ub = TWO_THIRDS * sum_y
    we = m.n_p * w
    di_d = (ua * c + ub * s - m.r_s * i_d + we * m.l_q * i_q) * m.ild
    di_q = (ub * c - ua * s - m.r_s * i_q - we * (m.l_d * i_d + m.psi)) * m.ilq
    return _hold_voltage(m, g_d, g_q, di_d, di_q, we, i_d, i_q)


def _rk4(m: _Machine, x: State, h: float, tl: float, modes: Modes,
         energy: list[float] | None) -> State:
    """One classical RK4 step of length h, the modes held. ``energy`` (tests) accumulates
    the integrals of the power into the winding, the copper loss, friction and the load."""
    i_d, i_q, w, th = x
    h2 = 0.5 * h
    a1, b1, c1, ud1, uq1 = _derivative(m, i_d, i_q, w, th, tl, modes)
    x1, y1, w1, t1 = i_d + h2 * a1, i_q + h2 * b1, w + h2 * c1, th + h2 * w
    a2, b2, c2, ud2, uq2 = _derivative(m, x1, y1, w1, t1, tl, modes)
    x2, y2, w2, t2 = i_d + h2 * a2, i_q + h2 * b2, w + h2 * c2, th + h2 * w1
    a3, b3, c3, ud3, uq3 = _derivative(m, x2, y2, w2, t2, tl, modes)
    x3, y3, w3, t3 = i_d + h * a3, i_q + h * b3, w + h * c3, th + h * w2
    a4, b4, c4, ud4, uq4 = _derivative(m, x3, y3, w3, t3, tl, modes)
    h6 = h / 6.0
    if energy is not None:
        pts = ((i_d, i_q, w, ud1, uq1), (x1, y1, w1, ud2, uq2), (x2, y2, w2, ud3, uq3),
               (x3, y3, w3, ud4, uq4))
        wts = (1.0, 2.0, 2.0, 1.0)
        for wt, (pd, pq, pw, ud, uq) in zip(wts, pts, strict=True):
            energy[0] += h6 * wt * 1.5 * (ud * pd + uq * pq)  # into the winding
            energy[1] += h6 * wt * 1.5 * m.r_s * (pd * pd + pq * pq)  # copper
            energy[2] += h6 * wt * m.b * pw * pw  # viscous friction
            energy[3] += h6 * wt * tl * pw  # the load
    return (i_d + h6 * (a1 + 2.0 * (a2 + a3) + a4), i_q + h6 * (b1 + 2.0 * (b2 + b3) + b4),
            w + h6 * (c1 + 2.0 * (c2 + c3) + c4), th + h6 * (w + 2.0 * (w1 + w2) + w3))


def _phase_currents(m: _Machine, x: State) -> tuple[float, float, float]:
    te = m.n_p * x[3]
    c = math.cos(te)
    s = math.sin(te)
    ia = x[0] * c - x[1] * s
    ib = x[0] * s + x[1] * c
    return ia, EX[1] * ia + EY[1] * ib, EX[2] * ia + EY[2] * ib


def _settle(m: _Machine, x: State, modes: Modes) -> State:
    """Decide the modes of the phases marked 0 (at or near zero current) at state x, and
    set the currents of those that stay blocked exactly to zero. ``modes`` is updated."""
    conducting = (modes[0] != 0) + (modes[1] != 0) + (modes[2] != 0)
    i_d, i_q, w, th = x
    if conducting <= 1:  # one phase cannot carry current alone: every phase is at zero
        modes[0] = modes[1] = modes[2] = 0
        spread, kmax, kmin = _emf_spread(m, w, th)
        if spread > m.v_dc and kmax != kmin:  # beyond v_dc line to line: that pair conducts
            modes[kmax] = -1
            modes[kmin] = 1
        return (0.0, 0.0, w, th)
    if conducting == 3:
        return x
    free = 0 if modes[0] == 0 else (1 if modes[1] == 0 else 2)
    te = m.n_p * th
    g_d = EX[free] * math.cos(te) + EY[free] * math.sin(te)
    g_q = EY[free] * math.cos(te) - EX[free] * math.sin(te)
    i_x = g_d * i_d + g_q * i_q
    if i_x >= ZERO_A or i_x <= -ZERO_A:  # its diode conducts
        modes[free] = 1 if i_x > 0.0 else -1
        return x
    y = (i_d - i_x * g_d, i_q - i_x * g_q, w, th)
    v = _free_voltage(m, y, modes, free)
    if v < 0.0:
        modes[free] = 1  # the lower diode conducts: the current leaves zero upwards
    elif v > m.v_dc:
        modes[free] = -1
    return y


def _guard(m: _Machine, x: State, modes: Modes, event: int, tl: float) -> float:
    """The event function of ``event`` at state x, positive while the modes hold: 0-2 a
    conducting phase's current (times its sign), 3 and 4 the blocked phase's terminal
    voltage against 0 and v_dc, 5 v_dc against the line-to-line back-EMF (all blocked);
    with a passive load 6 the speed (times its sign) and 7 a stuck rotor's margin."""
    if event < 3:
        return _phase_currents(m, x)[event] * modes[event]
    if event == 6:
        return modes[3] * x[2]
    if event == 7:
        assert m.load is not None
        return m.load.coulomb_nm - abs(_drive_torque(m, x, tl))
    if event == 5:
        return m.v_dc - _emf_spread(m, x[2], x[3])[0]
    free = 0 if modes[0] == 0 else (1 if modes[1] == 0 else 2)
    v = _free_voltage(m, x, modes, free)
    return v if event == 3 else m.v_dc - v


def _modes_of(m: _Machine, x: State) -> Modes:
    """Each phase's mode from its current's sign (0 below ZERO_A)."""
    return [0 if -ZERO_A < i < ZERO_A else (1 if i > 0.0 else -1)
            for i in _phase_currents(m, x)]


def _locate(m: _Machine, x: State, h: float, tl: float, modes: Modes, event: int,
            g_end: float) -> float:
    """The time within [0, h] at which ``event``'s guard reaches zero (Illinois regula
    falsi on RK4 steps from x; the guard is positive at x and ``g_end`` < 0 after h)."""
    g_a = _guard(m, x, modes, event, tl)
    if g_a <= 0.0:
        return 0.0
    tol = CROSSING_A if event < 3 else (CROSSING_V if event < 6 else CROSSING_M)
    return illinois(lambda t: _guard(m, _rk4(m, x, t, tl, modes, None), modes, event, tl),
                    h, g_a, g_end, tol, MAX_ITER)


def _events(m: _Machine, modes: Modes) -> tuple[int, ...]:
    """The guards that the modes have: each conducting current; the blocked phase's
    terminal within 0..v_dc; with all blocked, the line-to-line back-EMF within v_dc; with
    a passive load, the speed's sign or a stuck rotor's margin."""
    nfree = (modes[0] == 0) + (modes[1] == 0) + (modes[2] == 0)
    out: tuple[int, ...]
    if nfree == 3:
        out = (5,)
    else:
        out = tuple(k for k in range(3) if modes[k] != 0)
        if nfree == 1:
            out = (*out, 3, 4)
    if m.load is not None:
        out = (*out, 6 if modes[3] != 0 else 7)
    return out


def _substep(m: _Machine, x: State, h: float, tl: float, modes: Modes,
             energy: list[float] | None) -> State:
    """One substep of length h: RK4 in the modes held, split at each located event (at
    most MAX_EVENTS; then the rest runs in the modes it has)."""
    remaining = h
    for n_event in range(MAX_EVENTS + 1):
        xn = _rk4(m, x, remaining, tl, modes, None)
        first, t_first = -1, remaining
        if n_event < MAX_EVENTS:
            for event in _events(m, modes):
                g = _guard(m, xn, modes, event, tl)
                if g < 0.0:
                    t = _locate(m, x, remaining, tl, modes, event, g)
                    if first < 0 or t < t_first:
                        first, t_first = event, t
        if first < 0:
            if energy is not None:
                _rk4(m, x, remaining, tl, modes, energy)
            x = xn
            break
        if t_first > 0.0:
            if energy is not None:
                _rk4(m, x, t_first, tl, modes, energy)
            x = _rk4(m, x, t_first, tl, modes, None)
        remaining -= t_first
        if first < 3:  # a current reached zero: its phase blocks (or reverses)
            modes[first] = 0
            x = _settle(m, x, modes)
        elif first == 6:  # the speed reached zero: the rotor stops there
            x = (x[0], x[1], 0.0, x[3])
            modes[3] = _mechanical_mode(m, x, tl)
        elif first == 7:  # the drive passed the Coulomb level: the rotor breaks away
            modes[3] = 1 if _drive_torque(m, x, tl) > 0.0 else -1
        elif first == 5:  # the line-to-line back-EMF reached v_dc: that pair conducts
            _, kmax, kmin = _emf_spread(m, x[2], x[3])
            modes[kmax] = -1
            modes[kmin] = 1
        else:  # the blocked phase's terminal reached a rail: that diode conducts
            free = 0 if modes[0] == 0 else (1 if modes[1] == 0 else 2)
            modes[free] = 1 if first == 3 else -1
    if modes[0] == 0 or modes[1] == 0 or modes[2] == 0:
        x = _settle(m, x, modes)  # what the blocked phases drifted (rounding) set to zero
    return x


def make_open_stepper(p: PmsmParams, v_dc: float, dt: float, substeps: int,
                      load: PassiveLoad | None = None, peak: list[float] | None = None
                      ) -> Callable[..., State]:
    """``step(x, t_load, energy=None)``: one control period of the machine behind the open
    bridge, in ``substeps`` RK4 substeps with the zero crossings located; ``load`` a passive
    load on the shaft (``t_load`` is then the active part); ``peak`` gets the period's
    largest |phase current| and |speed| at the substeps' ends."""
    m = _Machine(p, v_dc, load)
    h = dt / substeps
    rng = range(substeps)

    def step(x: State, tl: float, energy: list[float] | None = None) -> State:
        modes = _modes_of(m, x)
        if load is not None:
            modes.append(_mechanical_mode(m, x, tl))
        x = _settle(m, x, modes)
        i_peak = w_peak = 0.0
        for _ in rng:
            x = _substep(m, x, h, tl, modes, energy)
            ia, ib, ic = dq_to_abc(x[0], x[1], m.n_p * x[3])
            i_peak = max(i_peak, abs(ia), abs(ib), abs(ic))
            w_peak = max(w_peak, abs(x[2]))
        if peak is not None:
            peak[0], peak[1] = i_peak, w_peak
        return x

    return step


def open_voltage(p: PmsmParams, v_dc: float, x: State, tl: float) -> tuple[float, float]:
    """(u_d, u_q) that the open bridge applies at state x (the trace's record of it)."""
    m = _Machine(p, v_dc)
    modes = _modes_of(m, x)
    y = _settle(m, x, modes)
    return _derivative(m, *y, tl, modes)[3:5]
