"""Passive loads on the shaft, inside the model: Coulomb friction, viscous friction and a fan.

A passive load only resists: its torque opposes the speed, and it never accelerates a
rotor from rest or reverses it. The load profiles of :mod:`drive_hil.emulator.load` are
active torques (a function of time that can drive a stopped rotor backwards). A passive
load depends on the speed, so it lives in the derivative that every RK4 stage sees:

    T_p = sign(omega) (T_c + k omega^2) + B_v omega

- The sign is the substep's mechanical mode, held over the substep. A speed that reaches zero
  inside a substep is located by regula falsi, and the rotor stops there.
- A stopped rotor sticks while the drive torque (motor minus active load) stays within the
  Coulomb level T_c. Its speed and angle derivatives are then zero. When the drive torque
  passes T_c it breaks away in that direction, at the located instant.

:func:`make_passive_stepper` wraps any motor kind's pure ``derivatives(x, u, params)``,
whose last input is the load torque. ``post`` applies the kind's own constraint at each
substep's end (the SRM's diode clamp). The compiled engine leaves passive loads to this module.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from drive_hil.emulator.plant.events import illinois

State = tuple[float, ...]
#: a speed reaching zero, and a stuck rotor's breakaway, are located to these
CROSSING_W = 1e-12  # rad/s
CROSSING_NM = 1e-9  # N m
MAX_EVENTS = 8
MAX_ITER = 60


@dataclass(frozen=True)
class PassiveLoad:
    """T_c [N m], B_v [N m s/rad], k [N m s^2/rad^2]."""

    coulomb_nm: float = 0.0
    viscous_nms: float = 0.0
    fan_k: float = 0.0

    def torque(self, omega: float, mode: int) -> float:
        """The load's torque against rotation in ``mode`` (+1 or -1) at ``omega``."""
        return mode * (self.coulomb_nm + self.fan_k * omega * omega) + self.viscous_nms * omega


class _Passive:
    """The stepper of :func:`make_passive_stepper`: its pieces as methods."""

    def __init__(self, derivatives: Callable[[Any, Any, Any], Sequence[float]], params: Any,
                 omega: int, theta: int, load: PassiveLoad, dt: float, substeps: int,
                 post: Callable[[list[float]], None] | None) -> None:
        self.derivatives, self.params, self.omega, self.theta = derivatives, params, omega, theta
        self.load, self.h, self.substeps, self.post = load, dt / substeps, substeps, post

    def drive_torque(self, x: State, u: tuple[float, ...]) -> float:
        """Motor torque minus the active load and the motor's own friction, at x."""
        return float(self.derivatives(x, u, self.params)[self.omega]) * self.params.j

    def f(self, x: State, u: tuple[float, ...], mode: int) -> list[float]:
        if mode == 0:  # stuck: no motion; the rest of the state moves on
            d = list(self.derivatives(x, u, self.params))
            d[self.omega] = 0.0
            d[self.theta] = 0.0
            return d
        t_p = self.load.torque(x[self.omega], mode)
        return list(self.derivatives(x, (*u[:-1], u[-1] + t_p), self.params))

    def rk4(self, x: State, u: tuple[float, ...], h: float, mode: int) -> State:
        k1 = self.f(x, u, mode)
        k2 = self.f(tuple(a + 0.5 * h * b for a, b in zip(x, k1, strict=True)), u, mode)
        k3 = self.f(tuple(a + 0.5 * h * b for a, b in zip(x, k2, strict=True)), u, mode)
        k4 = self.f(tuple(a + h * b for a, b in zip(x, k3, strict=True)), u, mode)
        nx = [a + h / 6.0 * (b1 + 2.0 * (b2 + b3) + b4)
              for a, b1, b2, b3, b4 in zip(x, k1, k2, k3, k4, strict=True)]
        if self.post is not None:
            self.post(nx)
        return tuple(nx)

    def guard(self, x: State, u: tuple[float, ...], mode: int) -> float:
        if mode != 0:
            return mode * x[self.omega]
        return self.load.coulomb_nm - abs(self.drive_torque(x, u))

    def decide(self, x: State, u: tuple[float, ...]) -> int:
        """The mode at x: the speed's sign, or at rest stuck or breaking away."""
        if x[self.omega] > 0.0:
            return 1
        if x[self.omega] < 0.0:
            return -1
        t = self.drive_torque(x, u)
        if abs(t) <= self.load.coulomb_nm:
            return 0
        return 1 if t > 0.0 else -1

    def locate(self, x: State, u: tuple[float, ...], h: float, mode: int,
               g_end: float) -> float:
        g_a = self.guard(x, u, mode)
        if g_a <= 0.0:
            return 0.0
        tol = CROSSING_W if mode != 0 else CROSSING_NM
        return illinois(lambda t: self.guard(self.rk4(x, u, t, mode), u, mode), h, g_a,
                        g_end, tol, MAX_ITER)

    def stop(self, x: State, u: tuple[float, ...]) -> tuple[State, int]:
        """The speed reached zero: the rotor stops there, and sticks or moves on."""
        stopped = list(x)
        stopped[self.omega] = 0.0
        return tuple(stopped), self.decide(tuple(stopped), u)

    def substep(self, x: State, u: tuple[float, ...], mode: int) -> tuple[State, int]:
        remaining = self.h
        for n_event in range(MAX_EVENTS + 1):
            xn = self.rk4(x, u, remaining, mode)
            g = self.guard(xn, u, mode)
            if g >= 0.0 or n_event == MAX_EVENTS:
                x = xn
                break
            t = self.locate(x, u, remaining, mode, g)
            if t > 0.0:
                x = self.rk4(x, u, t, mode)
            remaining -= t
            if mode != 0:
                x, mode = self.stop(x, u)
            else:  # the drive torque passed the Coulomb level: it breaks away
                mode = 1 if self.drive_torque(x, u) > 0.0 else -1
        if mode != 0 and x[self.omega] * mode < 0.0:  # what the event budget left
            x, mode = self.stop(x, u)
        return x, mode

    def __call__(self, x: State, u: tuple[float, ...]) -> State:
        mode = self.decide(x, u)
        for _ in range(self.substeps):
            x, mode = self.substep(x, u, mode)
        return x


def make_passive_stepper(derivatives: Callable[[Any, Any, Any], Sequence[float]], params: Any,
                         omega: int, theta: int, load: PassiveLoad, dt: float, substeps: int,
                         post: Callable[[list[float]], None] | None = None
                         ) -> Callable[[State, tuple[float, ...]], State]:
    """``step(x, u)``: one period of RK4 substeps with the passive load inside the model;
    ``u``'s last element is the active load torque; ``omega``, ``theta``: the state's speed
    and angle indices; ``post(x)`` the kind's own constraint at each substep's end."""
    return _Passive(derivatives, params, omega, theta, load, dt, substeps, post)
