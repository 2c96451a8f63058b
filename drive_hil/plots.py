"""PNG plots of a run from the plant's ground truth (matplotlib, no display needed)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from controller.references import RPM, SpeedReference
from drive_hil.scenario import Scenario


def write_plots(sc: Scenario, trace: dict[str, np.ndarray], out: Path,
                series: dict[str, list[float]] | None = None) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = trace["t"]
    if t.size == 0:
        return []
    ref = SpeedReference(sc.reference)
    w_ref = np.array([ref.speed(float(ti)) for ti in t]) / RPM
    paths = []

    fig, (a1, a2) = plt.subplots(2, 1, sharex=True, figsize=(8, 6))
    a1.plot(t, trace["omega_m"] / RPM, label="speed (plant)")
    a1.plot(t, w_ref, "--", label="command")
    a1.set_ylabel("speed [rpm]")
    a1.legend(loc="lower right")
    a1.grid(True, alpha=0.3)
    if "i_d" in trace:
        a2.plot(t, trace["i_d"], label="i_d (plant)")
        a2.axhline(sc.reference.i_d_a, ls="--", color="C1", label="i_d command")
        a2.set_ylabel("i_d [A]")
    else:
        a2.plot(t, trace["t_e"], lw=0.6, label="T_e (plant)")
        a2.plot(t, trace["t_load"], "--", label="T_L")
        a2.set_ylabel("torque [N m]")
    a2.set_xlabel("time [s]")
    a2.legend(loc="lower right")
    a2.grid(True, alpha=0.3)
    fig.suptitle(f"{sc.name}: speed and " + ("d-axis current" if "i_d" in trace else "torque"))
    paths.append(_save(fig, out / "speed.png", plt))

    fig, (a1, a2) = plt.subplots(2, 1, sharex=True, figsize=(8, 6))
    names = ("i_d", "i_q") if "i_d" in trace else ("i_1", "i_2", "i_3")
    for n in names:
        a1.plot(t, trace[n], lw=0.7, label=n)
    a1.set_ylabel("current [A]")
    a1.legend(loc="upper right")
    a1.grid(True, alpha=0.3)
    a2.plot(t, trace["t_e"], label="T_e")
    a2.plot(t, trace["t_load"], label="T_L")
    a2.set_ylabel("torque [N m]")
    a2.set_xlabel("time [s]")
    a2.legend(loc="upper right")
    a2.grid(True, alpha=0.3)
    fig.suptitle(f"{sc.name}: currents and torque")
    paths.append(_save(fig, out / "currents.png", plt))

    if series and series.get("t"):
        paths.append(_estimates_plot(sc, series, trace, out, plt))

    fig, ax = plt.subplots(figsize=(8, 4))
    for n in ("u_d", "u_q") if "u_d" in trace else ("u_1", "u_2", "u_3"):
        ax.plot(t, trace[n], lw=0.6, label=n)
    ax.set_ylabel("applied voltage [V]")
    ax.set_xlabel("time [s]")
    ax.legend(loc="upper right")
    ax.grid(True, alpha=0.3)
    fig.suptitle(f"{sc.name}: voltages applied by the inverter")
    paths.append(_save(fig, out / "voltages.png", plt))
    return paths


def _estimates_plot(sc: Scenario, series: dict[str, list[float]],
                    trace: dict[str, np.ndarray], out: Path, plt: Any) -> Path:
    """Seed 001 fig. 4: estimates of load torque, flux linkage and resistance against truth;
    for the SRM (seed 000) the five physical parameters against the plant's fundamental."""
    if sc.motor.kind == "srm":
        return _srm_estimates_plot(sc, series, out, plt)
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
    return _save(fig, out / "estimates.png", plt)


def _srm_estimates_plot(sc: Scenario, series: dict[str, list[float]], out: Path,
                        plt: Any) -> Path:
    from drive_hil.report import SRM_ESTIMATES, srm_truth

    truth = srm_truth(sc)
    te = np.asarray(series["t"])
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for name, sig in SRM_ESTIMATES.items():
        if sig in series:
            ax.plot(te, np.asarray(series[sig]) / truth[name] - 1.0, label=name)
    ax.axhline(0.0, ls="--", color="k", lw=0.8)
    ax.set_ylabel("estimate / truth - 1")
    ax.set_xlabel("time [s]")
    ax.legend(loc="upper right", ncol=5)
    ax.grid(True, alpha=0.3)
    fig.suptitle(f"{sc.name}: SRM estimates ({sc.controller.update_law}) against the "
                 "plant's fundamental")
    return _save(fig, out / "estimates.png", plt)


def _save(fig: object, path: Path, plt: object) -> Path:
    fig.tight_layout()  # type: ignore[attr-defined]
    fig.savefig(path, dpi=110)  # type: ignore[attr-defined]
    plt.close(fig)  # type: ignore[attr-defined]
    return path
