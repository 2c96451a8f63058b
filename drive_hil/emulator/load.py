"""Load-torque profiles: pure functions of simulated time."""

from __future__ import annotations

import math

import numpy as np

from drive_hil.config import LoadConfig
from drive_hil.emulator.plant.mechanics import PassiveLoad


def passive_load(cfg: LoadConfig) -> PassiveLoad | None:
    """The passive load of a :class:`LoadConfig` (friction, fan), else None."""
    if cfg.kind == "friction":
        return PassiveLoad(coulomb_nm=cfg.coulomb_nm, viscous_nms=cfg.viscous_nms)
    if cfg.kind == "fan":
        return PassiveLoad(fan_k=cfg.fan_k)
    return None


class LoadProfile:
    """The active load T_L(t) for a :class:`LoadConfig`: none, constant, step at start_s, or
    random (0 for a passive load: it lives in the plant, :func:`passive_load`).

    random: piecewise constant, a new value drawn uniformly from mean_nm +- bound_nm every
    hold_s between start_s and end_s (the seed-000 load test), reproducible from ``seed``.
    """

    def __init__(self, cfg: LoadConfig, seed: int = 1) -> None:
        self.cfg = cfg
        self._table: np.ndarray | None = None
        if cfg.kind == "random":
            span = (cfg.end_s if math.isfinite(cfg.end_s) else cfg.start_s + 3600.0) - cfg.start_s
            n = max(1, math.ceil(span / cfg.hold_s))
            rng = np.random.default_rng(seed)
            self._table = cfg.mean_nm + rng.uniform(-cfg.bound_nm, cfg.bound_nm, size=n)

    def __call__(self, t: float) -> float:
        c = self.cfg
        if c.kind in ("none", "friction", "fan") or t >= c.end_s:  # passive: in the plant
            return 0.0
        if c.kind == "constant":
            return c.torque_nm
        if t < c.start_s:
            return 0.0
        if c.kind == "step":
            return c.torque_nm
        assert self._table is not None
        i = min(int((t - c.start_s) / c.hold_s), len(self._table) - 1)
        return float(self._table[i])
