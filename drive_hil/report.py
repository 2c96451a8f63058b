"""report.json: measured outcome of a run, computed from the plant's ground truth."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from controller.references import RPM, SpeedReference
from drive_hil.scenario import Scenario


def tracking(sc: Scenario, trace: dict[str, np.ndarray]) -> dict[str, Any]:
    t = trace["t"]
    if t.size == 0:
        return {"speed_rms_error_rpm": None, "speed_final_error_rpm": None,
                "i_d_final_error_a": None, "speed_max_error_rpm": None}
    ref = SpeedReference(sc.reference)
    w_ref = np.array([ref.speed(float(ti)) for ti in t])
    err_rpm = (trace["omega_m"] - w_ref) / RPM
    final = t >= t[-1] - sc.criteria.final_window_s
    out: dict[str, Any] = {
        "speed_rms_error_rpm": float(np.sqrt(np.mean(err_rpm**2))),
        "speed_max_error_rpm": float(np.max(np.abs(err_rpm))),
        "speed_final_error_rpm": float(abs(np.mean(err_rpm[final]))),
        "final_window_s": sc.criteria.final_window_s,
    }
    if "i_d" in trace:
        out["i_d_final_error_a"] = float(abs(np.mean(trace["i_d"][final] - sc.reference.i_d_a)))
    return out


def torque_ripple(sc: Scenario, trace: dict[str, np.ndarray]) -> float | None:
    """Torque ripple over the steady intervals: rms of T_e minus its moving mean (a centred
    window of ``criteria.ripple_window_s``), divided by the mean |T_e| there. Steady: the
    speed command constant and not zero, from ``ripple_window_s`` after it became so."""
    t = trace["t"]
    if t.size < 10:
        return None
    ref = SpeedReference(sc.reference)
    w_ref = np.array([ref(float(ti))[0] for ti in t])
    dw = np.array([ref(float(ti))[1] for ti in t])
    dt = float(t[1] - t[0])
    win = max(3, round(sc.criteria.ripple_window_s / dt) | 1)
    te = trace["t_e"]
    mean = np.convolve(te, np.ones(win) / win, mode="same")
    steady = (np.abs(dw) < 1e-9) & (np.abs(w_ref) > 1e-6)
    # leave out the settling after each change and the window's own edges
    settle = np.convolve(~steady, np.ones(2 * win), mode="same") > 0
    steady &= ~settle
    if steady.sum() < win:
        return None
    level = float(np.mean(np.abs(te[steady])))
    if level <= 0:
        return None
    return float(np.sqrt(np.mean((te[steady] - mean[steady]) ** 2)) / level)


ESTIMATE_NAMES = {"R_s": "R_s_hat", "lambda_m": "Psi_m_hat", "T_L": "T_L_hat"}
SETTLE_BAND = 0.02


def estimates(sc: Scenario, series: dict[str, list[float]],
              trace: dict[str, np.ndarray]) -> dict[str, Any]:
    """For each enabled estimate: true, initial, final, rel_error, settle_time_s.

    The estimates are those the controller published on the bus (ControllerEstimates) as
    the emulator received them; the truth is the emulator's. settle_time_s is the first time
    from which the estimate stays within 2 % of the truth (for T_L, of the final load).
    """
    if sc.motor.kind == "srm":
        return _srm_estimates(sc, series)
    est = sc.controller.estimate
    p = sc.plant_params()
    model = sc.controller_model()
    enabled = {"R_s": est.resistance, "lambda_m": est.flux, "T_L": est.load}
    initial = {"R_s": est.r_s0 if est.r_s0 is not None else model.r_s,
               "lambda_m": est.psi_m0 if est.psi_m0 is not None else model.psi_m,
               "T_L": est.t_load0}
    out: dict[str, Any] = {}
    if not series or not any(enabled.values()):
        return out
    t_est = np.asarray(series["t"])
    t_end = float(trace["t"][-1]) if trace["t"].size else 0.0
    for name, signal in ESTIMATE_NAMES.items():
        if not enabled[name]:
            continue
        values = np.asarray(series[signal])
        if name == "T_L":
            truth_t = np.interp(t_est, trace["t"], trace["t_load"])
            true = float(trace["t_load"][-1])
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


SRM_ESTIMATES = {"r": "R_hat", "c0": "C0_hat", "c1": "C1_hat", "J": "J_hat", "B": "B_hat"}


def srm_truth(sc: Scenario) -> dict[str, float]:
    """The plant's r, c0 = psi_s a0, c1 = a1 / a0, J, B (the controller model's fundamental)."""
    p = sc.srm_params()
    return {"r": p.r, "c0": p.psi_s * p.a0, "c1": p.a1 / p.a0, "J": p.j, "B": p.b}


def _srm_estimates(sc: Scenario, series: dict[str, list[float]]) -> dict[str, Any]:
    """SRM adaptive laws: the physical parameters recovered from the estimated vector, against
    the plant's fundamental (c0 = psi_s a0, c1 = a1/a0), as published on the bus."""
    if not series or sc.controller.update_law == "known":
        return {}
    truth = srm_truth(sc)
    e = sc.controller.model_error
    initial = {"r": truth["r"] * (1 + e), "c0": truth["c0"] * (1 - e),
               "c1": truth["c1"] * (1 - e / 2), "J": truth["J"] * (1 + e),
               "B": truth["B"] * (1 + e)}
    out: dict[str, Any] = {}
    for name, sig in SRM_ESTIMATES.items():
        vals = np.asarray(series[sig])
        final = float(vals[-1])
        out[name] = {"true": truth[name], "initial": initial[name], "final": final,
                     "rel_error": abs(final - truth[name]) / abs(truth[name]),
                     "initial_rel_error": abs(initial[name] - truth[name]) / abs(truth[name])}
    return out


def _criterion(name: str, value: float | None, limit: float) -> dict[str, Any]:
    ok = value is not None and math.isfinite(value) and value <= limit
    return {"name": name, "value": value, "limit": limit if math.isfinite(limit) else None,
            "passed": bool(ok)}


def build_report(
    sc: Scenario,
    bus: str,
    emu: dict[str, Any],
    ctrl: dict[str, Any] | None,
    trace: dict[str, np.ndarray],
    processes: dict[str, int | None],
    wall_time_s: float,
    problems: list[str],
) -> dict[str, Any]:
    track = tracking(sc, trace)
    c_e2e = (ctrl or {}).get("e2e", {})
    e2e_all = {**c_e2e, **emu.get("e2e", {})}
    e2e_errors = sum(v.get("WRONGCRC", 0) + v.get("WRONGSEQUENCE", 0) + v.get("REPEATED", 0)
                     for v in e2e_all.values())
    sensor_lost = sum(c_e2e.get(m, {}).get("lost", 0) for m in ("EncoderSample", "PhaseCurrents"))
    lost = emu["commands"]["lost"] + sensor_lost
    frames = {
        "tx": emu["frames"]["tx"] + (ctrl or {}).get("frames", {}).get("tx", 0),
        "rx": emu["frames"]["rx"] + (ctrl or {}).get("frames", {}).get("rx", 0),
        "lost": lost,
        "late": emu["commands"]["late"],
        "e2e_errors": e2e_errors,
        "incomplete_samples": (ctrl or {}).get("incomplete_samples", 0),
        "rejected": emu["rx_counters"]["rejected"]
        + sum(v for k, v in (ctrl or {}).get("rx_rejected", {}).items() if k != "other_axis"),
    }
    cycles = max(1, emu["cycles"])
    misses = emu["commands"].get("deadline_misses", emu["commands"]["late"])
    cr = sc.criteria
    est = estimates(sc, emu.get("estimates_series", {}), trace)
    est_criteria = [_criterion(f"estimate_{name}_rel_error", e["rel_error"],
                               cr.estimate_rel_error) for name, e in est.items()
                    if math.isfinite(cr.estimate_rel_error)]
    if math.isfinite(cr.estimate_rel_error) and not est:
        est_criteria.append(_criterion("estimates_published", None, 0.0))
    criteria = [*est_criteria,
        _criterion("speed_final_error_rpm", track["speed_final_error_rpm"],
                   cr.speed_final_error_rpm),
        *([_criterion("i_d_final_error_a", track["i_d_final_error_a"], cr.i_d_final_error_a)]
          if "i_d_final_error_a" in track else []),
        _criterion("speed_rms_error_rpm", track["speed_rms_error_rpm"], cr.speed_rms_error_rpm),
        _criterion("lost_frames", float(lost), float(cr.lost_frames)),
        _criterion("completed_cycles", float(sc.cycles - emu["cycles"]), 0.0),
    ]
    if math.isfinite(cr.torque_ripple) and sc.motor.kind == "srm":
        criteria.append(_criterion("torque_ripple", torque_ripple(sc, trace), cr.torque_ripple))
    if math.isfinite(cr.miss_rate):
        criteria.append(_criterion("miss_rate", misses / cycles, cr.miss_rate))
    safe_ok = cr.safe_state_allowed or not emu["safe_state"]["entered"]
    passed = all(c["passed"] for c in criteria) and not problems and safe_ok
    return {
        "scenario": sc.name,
        "scenario_file": sc.source,
        "description": sc.description,
        "motor": sc.motor.kind,
        "mode": sc.run.mode,
        "bus": bus,
        "control_period_s": sc.run.control_period_s,
        "sim_time_s": emu["sim_time_s"],
        "wall_time_s": round(wall_time_s, 3),
        "realtime_factor": round(emu["sim_time_s"] / emu["wall_time_s"], 4)
        if emu["wall_time_s"] > 0 else None,
        "cycles": emu["cycles"],
        "processes": processes,
        "frames": frames,
        "tracking": track,
        "torque_ripple": torque_ripple(sc, trace) if sc.motor.kind == "srm" else None,
        "estimates": est,
        "latency_us": {k: emu["latency_us"][k] for k in ("p50", "p99", "max")},
        "latency_histogram": emu["latency_histogram"],
        **({"tick_jitter_us": emu["tick_jitter_us"], "tick_misses": emu["tick_misses"]}
           if "tick_jitter_us" in emu else {}),
        "deadline_misses": misses,
        "miss_rate": misses / cycles,
        "controller_compute_us": (ctrl or {}).get("compute_us"),
        "timing": {"emulator": emu.get("timing", {}), "controller": (ctrl or {}).get("timing", {}),
                   "compute_overruns": (ctrl or {}).get("compute_overruns", 0)},
        "faults": fault_table(sc, emu, ctrl),
        "events": emu.get("events", []),
        "e2e": e2e_all,
        "safe_state": emu["safe_state"],
        "emulator": {k: v for k, v in emu.items() if k != "estimates_series"},
        "controller": ctrl,
        "problems": problems,
        "criteria": criteria,
        "passed": bool(passed),
    }


def fault_table(sc: Scenario, emu: dict[str, Any], ctrl: dict[str, Any] | None
                ) -> list[dict[str, Any]]:
    """One entry per configured fault: injected by the sender, detected by the receiver."""
    from drive_hil.faults import detected, direction_of
    from drive_hil.scenario import WIRE_FAULTS

    out = []
    c = ctrl or {}
    for i, f in enumerate(sc.faults):
        key = str(i)
        injected = (int(emu.get("faults_injected", {}).get(key, 0))
                    + int(c.get("faults_injected", {}).get(key, 0)))
        entry: dict[str, Any] = {"kind": f.kind, "target": f.target, "start_s": f.start_s,
                                 "end_s": f.end_s if math.isfinite(f.end_s) else None,
                                 "injected": injected, "detected": None}
        if f.kind in WIRE_FAULTS:
            direction = direction_of(f)
            receiver = c if direction == "sensor" else emu
            timing = receiver.get("timing", {})
            extra = {
                "timeouts": {m: t.get("no_new_data", 0) for m, t in timing.items()},
                "late_intervals": {m: t.get("late", 0) for m, t in timing.items()},
                "lost": emu["commands"]["lost"] if direction == "command"
                else c.get("incomplete_samples", 0),
                "lost_or_late_commands": emu["commands"]["lost"] + emu["commands"]["late"],
            }
            entry["direction"] = direction
            entry["detected"] = detected(f, receiver.get("e2e", {}), extra)
        out.append(entry)
    return out
