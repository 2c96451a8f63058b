"""The PMSM of seed 001: its registry entry (table, plant, stage, report series, plots)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from drive_hil.config import Scenario
from drive_hil.models.pmsm import (
    DRIFTABLE,
    PmsmControllerSettings,
    PmsmCriteria,
    PmsmParams,
)
from drive_hil.motors import register
from drive_hil.motors.base import MotorKind, Series, Trace
from drive_hil.trace import interp, last

#: report name -> ControllerEstimates signal
ESTIMATE_NAMES = {"R_s": "R_s_hat", "psi_m": "Psi_m_hat", "T_L": "T_L_hat"}
SETTLE_BAND = 0.02


def estimates(sc: Scenario, series: Series, trace: Trace) -> dict[str, Any]:
    """For each enabled estimate: true, initial, final, rel_error, settle_time_s.

    The estimates are those the controller published on the bus (ControllerEstimates) as
    the emulator received them; the truth is the emulator's. settle_time_s is the first time
    from which the estimate stays within 2 % of the truth (for T_L, of the final load).
    """
    est = sc.controller.settings.estimate
    p = sc.plant_params()
    model = sc.controller_model()
    enabled = {"R_s": est.resistance, "psi_m": est.flux, "T_L": est.load}
    initial = {"R_s": est.r_s0 if est.r_s0 is not None else model.r_s,
               "psi_m": est.psi_m0 if est.psi_m0 is not None else model.psi_m,
               "T_L": est.t_load0}
    out: dict[str, Any] = {}
    if not series or not any(enabled.values()):
        return out
    t_est = np.asarray(series["t"])
    t_end = last(trace, "t") or 0.0
    for name, signal in ESTIMATE_NAMES.items():
        if not enabled[name]:
            continue
        values = np.asarray(series[signal])
        if name == "T_L":
            truth_t = interp(trace, t_est, "t_load")
            true = last(trace, "t_load") or 0.0
        else:
            true = p.r_s if name == "R_s" else p.psi_m
            truth_t = np.full_like(values, true)
        final = float(values[-1])
        scale = abs(true) if true else 1.0
        outside = np.nonzero(np.abs(values - truth_t) > SETTLE_BAND * scale)[0]
        if outside.size == 0:
            settle: float | None = float(t_est[0])
        elif outside[-1] + 1 < values.size:
            settle = float(t_est[outside[-1] + 1])
        else:
            settle = None
        out[name] = {
            "true": true,
            "initial": initial[name],
            "final": final,
            "rel_error": abs(final - true) / scale,
            "settle_time_s": settle,
            "samples": int(values.size),
            "t_end_s": t_end,
        }
    return out


def estimates_plot(sc: Scenario, series: Series, trace: Mapping[str, np.ndarray], out: Path,
                   plt: Any) -> Any:
    """Seed 001 fig. 4: estimates of load torque, flux linkage and resistance against truth
    (``trace``: the plots' envelope of the plant trace)."""
    p = sc.plant_params()
    te = np.asarray(series["t"])
    fig, axes = plt.subplots(3, 1, sharex=True, figsize=(8, 7))
    rows = [("T_L_hat", "load torque [N m]", None), ("Psi_m_hat", "flux linkage [Wb]", p.psi_m),
            ("R_s_hat", "resistance [ohm]", p.r_s)]
    for ax, (sig, label, true) in zip(axes, rows, strict=True):
        ax.plot(te, series[sig], label="estimate (from the bus)")
        if true is None:
            ax.plot(trace["t"], trace["t_load"], "--", label="true")
        else:
            ax.axhline(true, ls="--", color="C1", label="true")
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
        ax.legend(loc="lower right")
    axes[-1].set_xlabel("time [s]")
    fig.suptitle(f"{sc.name}: estimates against the plant's truth")
    return fig


if TYPE_CHECKING:  # mypy checks the factories named below against the nodes' Protocols
    from drive_hil.controller.stages.pmsm import PmsmStage
    from drive_hil.emulator.adapters.pmsm import PmsmAdapter
    from drive_hil.motors.base import PlantFactory, StageFactory

    _plant: PlantFactory = PmsmAdapter
    _stage: StageFactory = PmsmStage

def tracking_criteria(sc: Scenario, track: dict[str, Any],
                      measured: dict[str, Any]) -> list[tuple[str, float | None, float]]:
    """The mean i_d error over the final window (the field-oriented current's set point)."""
    if "i_d_final_error_a" not in track:
        return []
    return [("i_d_final_error_a", track["i_d_final_error_a"],
             sc.criteria.settings.i_d_final_error_a)]


KIND = register(MotorKind(
    name="pmsm",
    description="permanent-magnet synchronous motor, seed 001 (input-output linearization, "
                "MRAS load torque, flux and resistance estimation)",
    table=PmsmParams,
    plant="drive_hil.emulator.adapters.pmsm:PmsmAdapter",
    stage="drive_hil.controller.stages.pmsm:PmsmStage",
    estimates=estimates,
    driftable=DRIFTABLE,
    current_series=("i_d", "i_q"),
    voltage_series=("u_d", "u_q"),
    speed_companion=("i_d", "i_d_a"),
    estimates_plot=estimates_plot,
    controller_table=PmsmControllerSettings,
    criteria_table=PmsmCriteria,
    tracking_criteria=tracking_criteria,
    # the two-level bridge's linear range: a star phase voltage of at most v_dc / sqrt 3
    max_phase_voltage=lambda v_dc: v_dc / math.sqrt(3.0),
    units={
        "r_s": ("R_s", "ohm", "stator resistance per phase"),
        "l_d": ("L_d", "H", "d-axis inductance"),
        "l_q": ("L_q", "H", "q-axis inductance"),
        "psi_m": ("lambda_m", "Wb", "permanent-magnet flux linkage (Psi_m_hat on the wire)"),
        "n_p": ("P", "", "pole pairs: theta_e = P theta_m"),
        "j": ("J", "kg m^2", "rotor inertia (with the coupled load)"),
        "b": ("B", "N m s/rad", "viscous friction"),
    },
    conventions={
        "angle_zero": "RotorAngle 0 is where the d axis (the magnet's north pole) lies on the "
                      "axis of phase a; the electrical angle is theta_e = n_p theta_m",
        "rotation": "positive speed turns the field a -> b -> c (phase b lags a by 120 deg)",
        "transform": "amplitude-invariant Clarke and Park: i_alpha = (2 i_a - i_b - i_c) / 3, "
                     "i_beta = (i_b - i_c) / sqrt 3, i_d = i_alpha cos theta_e + i_beta sin "
                     "theta_e, i_q = -i_alpha sin theta_e + i_beta cos theta_e; torque "
                     "T_e = 3/2 n_p (psi_m i_q + (L_d - L_q) i_d i_q)",
        "currents": "Current_a/b/c are the phase currents into the star-connected winding",
    },
))
