"""The 6/4 SRM of seed 000: its registry entry (table, plant, stage, report series, plots)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from drive_hil.config import Scenario
from drive_hil.errors import ConfigError
from drive_hil.models.srm import (
    DRIFTABLE,
    SrmControllerSettings,
    SrmCriteria,
    SrmModel,
    SrmParams,
)
from drive_hil.motors import register
from drive_hil.motors.base import MotorKind, Series, table_of
from drive_hil.references import SpeedReference
from drive_hil.trace import Trace, as_source

#: report name -> ControllerEstimates signal
ESTIMATE_NAMES = {"r": "R_hat", "c0": "C0_hat", "c1": "C1_hat", "J": "J_hat", "B": "B_hat"}

SrmTable = table_of(SrmParams, "SrmTable", matched=(
    bool, False, "a2 = a3 = 0: the plant is exactly the controller's model (convergence tests)"))


def to_params(table: Any) -> SrmParams:
    values = {k: getattr(table, k) for k in SrmParams.__dataclass_fields__}
    p = SrmParams(**values)
    return p.matched if table.matched else p


def truth(sc: Scenario) -> dict[str, float]:
    """The plant's r, c0 = psi_s a0, c1 = a1 / a0, J, B (the controller model's fundamental)."""
    m = SrmModel.of(sc.plant_params())
    return {"r": m.r, "c0": m.c0, "c1": m.c1, "J": m.j, "B": m.b}


def estimates(sc: Scenario, series: Series, trace: Trace) -> dict[str, Any]:
    """SRM adaptive laws: the physical parameters recovered from the estimated vector, against
    the plant's fundamental (c0 = psi_s a0, c1 = a1/a0), as published on the bus."""
    if not series or sc.controller.settings.update_law == "known":
        return {}
    true = truth(sc)
    m0 = SrmModel.of(sc.plant_params()).perturbed(sc.controller.settings.model_error)
    initial = {"r": m0.r, "c0": m0.c0, "c1": m0.c1, "J": m0.j, "B": m0.b}
    out: dict[str, Any] = {}
    for name, sig in ESTIMATE_NAMES.items():
        vals = np.asarray(series[sig])
        final = float(vals[-1])
        out[name] = {"true": true[name], "initial": initial[name], "final": final,
                     "rel_error": abs(final - true[name]) / abs(true[name]),
                     "initial_rel_error": abs(initial[name] - true[name]) / abs(true[name])}
    return out


def torque_ripple(sc: Scenario, trace: Trace) -> float | None:
    """Torque ripple over the steady intervals: rms of T_e minus its moving mean (a centred
    window of ``criteria.ripple_window_s``), divided by the mean |T_e| there. Steady: the
    speed command constant and not zero, from ``ripple_window_s`` after it became so. Read
    chunk by chunk, each with a halo of two windows, so that the windows see what they would
    see on the whole trace."""
    src = as_source(trace)
    if src.size < 10:
        return None
    t01 = next(src.chunks(["t"], rows=2))
    dt = float(t01.core("t")[1] - t01.core("t")[0])
    win = max(3, round(sc.criteria.settings.ripple_window_s / dt) | 1)
    if 2 * win >= src.size:  # too short to have a steady interval of one window: no value
        return None
    ref = SpeedReference(sc.reference)
    n_steady = 0
    s_abs = s_sq = 0.0
    for c in src.chunks(["t", "t_e"], halo=2 * win):
        t, te = c.cols["t"], c.cols["t_e"]
        w_ref = np.array([ref(float(ti))[0] for ti in t])
        dw = np.array([ref(float(ti))[1] for ti in t])
        mean = np.convolve(te, np.ones(win) / win, mode="same")
        steady = (np.abs(dw) < 1e-9) & (np.abs(w_ref) > 1e-6)
        # leave out the settling after each change and the window's own edges
        settle = np.convolve(~steady, np.ones(2 * win), mode="same") > 0
        steady &= ~settle
        core = slice(c.left, c.left + c.hi - c.lo)
        st, te_c, mean_c = steady[core], te[core], mean[core]
        n_steady += int(st.sum())
        s_abs += np.sum(np.abs(te_c[st]))
        s_sq += np.sum((te_c[st] - mean_c[st]) ** 2)
    if n_steady < win:
        return None
    level = float(s_abs / n_steady)
    if level <= 0:
        return None
    return float(np.sqrt(s_sq / n_steady) / level)


def measures(sc: Scenario, trace: Trace) -> dict[str, Any]:
    """report.json's torque_ripple (seed 000's measure of the commutators)."""
    return {"torque_ripple": torque_ripple(sc, trace)}


def criteria(sc: Scenario, track: dict[str, Any],
             measured: dict[str, Any]) -> list[tuple[str, float | None, float]]:
    limit = sc.criteria.settings.torque_ripple
    return [("torque_ripple", measured["torque_ripple"], limit)] if math.isfinite(limit) else []


def estimates_plot(sc: Scenario, series: Series, trace: Any, out: Path, plt: Any) -> Any:
    """The five physical estimates against the plant's fundamental, relative."""
    true = truth(sc)
    te = np.asarray(series["t"])
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for name, sig in ESTIMATE_NAMES.items():
        if sig in series:
            ax.plot(te, np.asarray(series[sig]) / true[name] - 1.0, label=name)
    ax.axhline(0.0, ls="--", color="k", lw=0.8)
    ax.set_ylabel("estimate / truth - 1")
    ax.set_xlabel("time [s]")
    ax.legend(loc="upper right", ncol=5)
    ax.grid(True, alpha=0.3)
    fig.suptitle(f"{sc.name}: SRM estimates ({sc.controller.settings.update_law}) against the "
                 "plant's fundamental")
    return fig


def check(sc: Scenario) -> None:
    c = sc.controller.settings
    k_a, k_w = c.lambda_p + c.lambda_w, c.lambda_p * c.lambda_w
    if c.k_e0 >= k_a * k_w:
        # s^3 + K_a s^2 + K_w s + K_e0 is stable only for K_e0 < K_a K_w (Routh)
        raise ConfigError(f"controller.k_e0 = {c.k_e0:g} makes the SRM speed loop unstable: "
                          f"it must stay below (lambda_p + lambda_w) lambda_p lambda_w = "
                          f"{k_a * k_w:g}")


if TYPE_CHECKING:  # mypy checks the factories named below against the nodes' Protocols
    from drive_hil.controller.stages.srm import SrmStage
    from drive_hil.emulator.adapters.srm import SrmAdapter
    from drive_hil.motors.base import PlantFactory, StageFactory

    _plant: PlantFactory = SrmAdapter
    _stage: StageFactory = SrmStage

KIND = register(MotorKind(
    name="srm",
    # three asymmetric half bridges: each phase switched to +-v_dc
    max_phase_voltage=lambda v_dc: v_dc,
    dead_time=False,  # each leg is one switch and one diode: nothing to blank
    description="3-phase 6/4 switched reluctance motor, seed 000 (commutators, "
                "feedback-linearizing control, five adaptive update laws)",
    table=SrmTable,
    to_params=to_params,
    plant="drive_hil.emulator.adapters.srm:SrmAdapter",
    stage="drive_hil.controller.stages.srm:SrmStage",
    estimates=estimates,
    driftable=DRIFTABLE,
    current_series=("i_1", "i_2", "i_3"),
    voltage_series=("u_1", "u_2", "u_3"),
    controller_table=SrmControllerSettings,
    criteria_table=SrmCriteria,
    measures=measures,
    criteria=criteria,
    estimates_plot=estimates_plot,
    check=check,
    units={
        "n_r": ("N_r", "", "rotor poles (6/4: 4)"),
        "r": ("r", "ohm", "phase resistance"),
        "psi_s": ("psi_s", "H", "scale of the inductance profile's Fourier coefficients"),
        "a0": ("a0", "", "mean inductance coefficient: L_j = psi_s (a0 - a1 cos theta_j - "
                         "a2 cos 2 theta_j - a3 cos 3 theta_j)"),
        "a1": ("a1", "", "fundamental of the inductance profile"),
        "a2": ("a2", "", "second harmonic"),
        "a3": ("a3", "", "third harmonic"),
        "j": ("J", "kg m^2", "rotor inertia (with the coupled load)"),
        "b": ("B", "N m s/rad", "viscous friction"),
        "matched": ("", "", "true: a2 = a3 = 0 (the controller's model matches the plant)"),
    },
    conventions={
        "angle_zero": "RotorAngle 0 is where phase 1 is unaligned (its inductance lowest); "
                      "phase j's angle is theta_j = n_r theta - (j - 1) 2 pi / 3",
        "phases": "Voltage_a/b/c and Current_a/b/c are phases 1, 2, 3 of asymmetric half "
                  "bridges: |u_j| <= v_dc, the current cannot go negative (the diodes)",
    },
))
