"""PNG plots of a run from the plant's ground truth (matplotlib, no display needed)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from drive_hil import motors
from drive_hil.config import Scenario
from drive_hil.references import SpeedReference
from drive_hil.trace import Trace, as_source, envelope
from drive_hil.units import RPM


def write_plots(sc: Scenario, full: Trace, out: Path,
                series: dict[str, Any] | None = None) -> list[Path]:
    """speed.png, currents.png, voltages.png (and estimates.png): each drawn from a min/max
    envelope of at most a few thousand points per line, which covers the same pixels as the
    whole trace and keeps memory flat however long the run."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    kind = motors.get(sc.motor.kind)
    companion = kind.speed_companion
    names = ["omega_m", "t_e", "t_load", *kind.current_series, *kind.voltage_series,
             *([companion[0]] if companion else [])]
    src = as_source(full)
    trace = envelope(src, [n for n in dict.fromkeys(names) if n in src.names])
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
    if companion is not None:
        name, ref_key = companion
        a2.plot(t, trace[name], label=f"{name} (plant)")
        a2.axhline(getattr(sc.reference, ref_key), ls="--", color="C1", label=f"{name} command")
        a2.set_ylabel(f"{name} [A]")
    else:
        a2.plot(t, trace["t_e"], lw=0.6, label="T_e (plant)")
        a2.plot(t, trace["t_load"], "--", label="T_L")
        a2.set_ylabel("torque [N m]")
    a2.set_xlabel("time [s]")
    a2.legend(loc="lower right")
    a2.grid(True, alpha=0.3)
    fig.suptitle(f"{sc.name}: speed and " + (companion[0] if companion else "torque"))
    paths.append(_save(fig, out / "speed.png", plt))

    fig, (a1, a2) = plt.subplots(2, 1, sharex=True, figsize=(8, 6))
    for n in kind.current_series:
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

    if series and len(series.get("t", ())) and kind.estimates_plot is not None:
        paths.append(_save(kind.estimates_plot(sc, series, trace, out, plt),
                           out / "estimates.png", plt))

    fig, ax = plt.subplots(figsize=(8, 4))
    for n in kind.voltage_series:
        ax.plot(t, trace[n], lw=0.6, label=n)
    ax.set_ylabel("applied voltage [V]")
    ax.set_xlabel("time [s]")
    ax.legend(loc="upper right")
    ax.grid(True, alpha=0.3)
    fig.suptitle(f"{sc.name}: voltages applied by the inverter")
    paths.append(_save(fig, out / "voltages.png", plt))
    return paths


def _save(fig: object, path: Path, plt: object) -> Path:
    fig.tight_layout()  # type: ignore[attr-defined]
    fig.savefig(path, dpi=110)  # type: ignore[attr-defined]
    plt.close(fig)  # type: ignore[attr-defined]
    return path
