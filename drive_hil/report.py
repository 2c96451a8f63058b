"""report.json: measured outcome of a run, computed from the plant's ground truth."""

from __future__ import annotations

import dataclasses
import hashlib
import math
from pathlib import Path
from typing import Any

import numpy as np

from drive_hil import motors
from drive_hil.config import Scenario
from drive_hil.faults import PLANT_FAULTS, fault_table
from drive_hil.references import SpeedReference
from drive_hil.summaries import ControllerSummary, EmulatorSummary
from drive_hil.trace import Trace, as_source, last
from drive_hil.units import RPM


def tracking(sc: Scenario, trace: Trace) -> dict[str, Any]:
    """Speed error against the reference (rms, max, mean over the final window) and the mean
    i_d error there, read chunk by chunk."""
    src = as_source(trace)
    t_end = last(src, "t")
    if t_end is None:
        return {"speed_rms_error_rpm": None, "speed_final_error_rpm": None,
                "i_d_final_error_a": None, "speed_max_error_rpm": None}
    ref = SpeedReference(sc.reference)
    has_i_d = "i_d" in src.names
    sq = final_err = final_i_d = 0.0
    worst = -np.inf
    n = n_final = 0
    for c in src.chunks(["t", "omega_m", *(["i_d"] if has_i_d else [])]):
        t = c.core("t")
        w_ref = np.array([ref.speed(float(ti)) for ti in t])
        err_rpm = (c.core("omega_m") - w_ref) / RPM
        final = t >= t_end - sc.criteria.final_window_s
        sq += np.sum(err_rpm**2)
        worst = max(worst, float(np.max(np.abs(err_rpm))))
        final_err += np.sum(err_rpm[final])
        n += t.size
        n_final += int(final.sum())
        if has_i_d:
            final_i_d += np.sum(c.core("i_d")[final] - sc.reference.i_d_a)
    out: dict[str, Any] = {
        "speed_rms_error_rpm": float(np.sqrt(sq / n)),
        "speed_max_error_rpm": worst,
        "speed_final_error_rpm": float(abs(final_err / n_final)),
        "final_window_s": sc.criteria.final_window_s,
    }
    if has_i_d:
        out["i_d_final_error_a"] = float(abs(final_i_d / n_final))
    return out


def estimates(sc: Scenario, series: dict[str, list[float]],
              trace: Trace) -> dict[str, Any]:
    """report.json "estimates": the motor kind's comparison of published estimates to truth."""
    return motors.get(sc.motor.kind).estimates(sc, series, trace)


def _sha256(path: str | Path) -> str | None:
    try:
        return hashlib.sha256(Path(path).read_bytes()).hexdigest()
    except OSError:
        return None


def provenance(sc: Scenario) -> dict[str, Any]:
    """What a run was, so that it can be repeated: drive-hil's version, the SHA-256 of the DBC
    and of the scenario file, the overrides applied, and the resolved motor, inverter and
    sensor parameters."""
    from drive_hil import __version__
    from drive_hil.wire.protocol import Protocol, default_dbc_path

    p = Protocol(sc.run.axis, frame_format=sc.run.frame_format)
    model = sc.controller_model()
    return {
        "drive_hil_version": __version__,
        "dbc": default_dbc_path(sc.run.frame_format).name,
        "dbc_sha256": _sha256(default_dbc_path(sc.run.frame_format)),
        "scenario_sha256": _sha256(sc.source) if sc.source else None,
        "overrides": list(sc.overrides),
        "motor": {"kind": sc.motor.kind, **dataclasses.asdict(sc.motor.params)},
        "controller_model": (dataclasses.asdict(model) if dataclasses.is_dataclass(model)
                             and not isinstance(model, type) else None),
        "inverter": {"v_dc": sc.plant.v_dc, "max_current_a": sc.plant.max_current_a,
                     "max_speed_rpm": sc.plant.max_speed_rpm},
        "sensors": {"encoder_counts_per_turn": p.encoder_counts,
                    "encoder_resolution_rad": p.angle_resolution,
                    "angle": "mechanical, truncated to the last full count",
                    "current_resolution_a": float(
                        p.currents.signal("Current_a")["scale"])},
        "timing": {"mode": sc.run.mode, "frame_format": sc.run.frame_format,
                   "control_period_s": sc.run.control_period_s,
                   "status_period_s": sc.run.status_period_s, "substeps": sc.plant.substeps},
    }


#: the sides a problem can name: the rig (the emulator, its host, the run itself), the
#: controller under test, or the bus (another sender, the wire's ranges)
RIG, CONTROLLER, BUS = "rig", "controller", "bus"
#: exit status of a run that failed on the rig's side (a controller's failure is 1)
RIG_EXIT = 3


def side_of(problem: str) -> str:
    """The side a problem line names (its prefix)."""
    head = problem.partition(":")[0]
    return head if head in (RIG, CONTROLLER, BUS) else RIG


def _rate(hz: float) -> str:
    return f"{hz / 1000:g} kHz" if hz >= 1000 else f"{hz:g} Hz"


def rig_overrun_problem(sc: Scenario, emu: EmulatorSummary) -> str:
    """One line for a run the rig could not hold, its host's floor beside it."""
    o = emu.get("overrun") or {}
    floor = emu.get("floor") or {}
    sched = (emu.get("engine") or {}).get("sched", "other")
    hz = 1.0 / sc.run.control_period_s
    floor_text = (f"; the host's timer floor before the run: {floor['late_rate']:.2%} of "
                  f"{floor['ticks']} ticks late" if floor.get("ticks") else "")
    return (f"rig: the emulator could not hold {_rate(hz)} on this host: "
            f"{o.get('periods', 0)} of {emu.get('cycles', 0)} periods overran "
            f"({o.get('events', 0)} late wake-ups, worst {o.get('worst_late_us', 0):.0f} us; "
            f"run.max_overrun_rate = {sc.run.max_overrun_rate:g}; scheduler {sched})"
            f"{floor_text}; `drive-hil doctor` lists the rates this host holds")


def problems_of(sc: Scenario, emu: EmulatorSummary | None, ctrl: ControllerSummary | None,
                controller_expected: bool = True) -> list[str]:
    """How each node ended, each line naming its side. The one place that says it: the
    runner, the emulator alone and the in-process API all use it."""
    out = []
    if controller_expected:
        if ctrl is None:
            out.append("controller: wrote no results")
        elif ctrl.get("exit_reason") != "finished":
            out.append(f"controller: ended: {ctrl.get('exit_reason')}"
                       + (f" ({ctrl['why']})" if ctrl.get("why") else ""))
    if emu is None:
        return [*out, "rig: the emulator wrote no results"]
    reason = emu.get("exit_reason")
    safe = emu.get("safe_state") or {}
    if reason == "rig_overrun":
        out.append(rig_overrun_problem(sc, emu))
    elif reason == "plant_error":
        why = next((e.get("reason", "") for e in emu.get("events") or []
                    if e.get("event") == "plant_error"), "")
        out.append(f"rig: the plant failed: {why}")
    elif reason == "no_controller":
        out.append("controller: " + (safe.get("reason") or "no controller answered within "
                                     f"{sc.run.startup_timeout_s:g} s"))
    elif reason not in ("finished", "interrupted"):
        # the safe state: the controller's commands (or their absence) brought it, or a
        # fault the scenario injected did
        cause = injected_cause(sc, safe.get("at_s")) if safe.get("entered") else None
        out.append(f"controller: the emulator ended in its safe state ({reason})"
                   + (f" at {safe['at_s']:.4f} s" if cause else "")
                   + (f": {safe['reason']}" if safe.get("entered") and safe.get("reason")
                      else "")
                   + (f", {cause}" if cause else ""))
    return out


#: what each injected fault kind does, for a line that names it
_FAULT_WORDS = {"silence": "silenced", "drop": "dropped frames of", "burst_loss":
                "dropped bursts of", "delay": "delayed", "corrupt": "corrupted",
                "wrong_crc": "spoiled the CRC of", "wrong_counter": "shifted the counter of",
                "duplicate": "duplicated", "reorder": "reordered"}


def injected_cause(sc: Scenario, at_s: float | None) -> str | None:
    """The injected fault whose window holds ``at_s``, or ended at most a watchdog's time
    before it (the trip a fault causes comes that late), in words; None for none."""
    if at_s is None:
        return None
    grace = sc.run.watchdog_periods * sc.run.control_period_s + 1e-9
    for i, f in enumerate(sc.faults):
        if f.start_s <= at_s <= f.end_s + grace:
            end = f"{f.end_s:g} s" if math.isfinite(f.end_s) else "the end"
            what = (f"the scenario's fault {i} {_FAULT_WORDS[f.kind]} the {f.target} frames"
                    if f.kind in _FAULT_WORDS
                    else f"the scenario's fault {i} ({f.kind} of the {PLANT_FAULTS[f.kind]})")
            return (f"while {what} ({f.start_s:g} s to {end}): the reaction to that injected "
                    "fault (criteria.safe_state_allowed = true lets a run pass with it)")
    return None


def second_senders(sc: Scenario, emu: EmulatorSummary, ctrl: ControllerSummary | None) -> list[str]:
    """Frames on a node's own IDs that it did not send: another node of its kind on the axis
    (two runs on one bus and axis, a forgotten ECU)."""
    out = []
    n = emu.get("rx_counters", {}).get("foreign_sender", 0)
    if n:
        out.append(f"bus: another sender on axis {sc.run.axis}: {n} frames with the "
                   "emulator's IDs "
                   "(its sensor frames, EmulatorStatus) that this emulator did not "
                   "send: is a second emulator on the bus?")
    n = ctrl["rx_rejected"].get("foreign_sender", 0) if ctrl is not None else 0
    if n:
        out.append(f"bus: another sender on axis {sc.run.axis}: {n} frames with the "
                   "controller's IDs (VoltageCommand, ControllerEstimates, DriveRequest) that this "
                   "controller did not send: is a second controller on the bus?")
    return out


def period_problems(sc: Scenario, emu: EmulatorSummary, ctrl: ControllerSummary | None
                    ) -> list[str]:
    """A controller at another period than the run's: drive-hil's own checks the period the
    emulator announces (EmulatorTiming); in real time the emulator checks the commands'
    intervals against the control period."""
    out = []
    cp = sc.run.control_period_s
    announced = ctrl["emulator_period_s"] if ctrl is not None else None
    if announced is not None and abs(announced - cp) > 0.5e-6:
        out.append("controller: the emulator announced a control period of "
                   f"{announced * 1e3:.4g} ms, "
                   f"the controller runs at {cp * 1e3:.4g} ms")
    cmd = (emu.get("timing") or {}).get("VoltageCommand")
    if sc.run.mode == "realtime" and cmd and cmd.get("frames", 0) > 10:
        off = cmd.get("early", 0) + cmd.get("late", 0)
        if off > 0.5 * cmd["frames"]:
            out.append(f"controller: {off} of {cmd['frames']} command intervals were outside "
                       f"the control period's tolerance ({cmd.get('early', 0)} early, "
                       f"{cmd.get('late', 0)} late): is the controller running at "
                       f"{cp * 1e3:.4g} ms?")
    return out


def saturation_problems(emu: EmulatorSummary) -> list[str]:
    """Sensor values the wire's range clipped: the controller saw a false value."""
    out = []
    for signal, s in (emu.get("sensor_saturation") or {}).items():
        what = "RotorSpeed" if signal == "RotorSpeed" else "a phase current (Current_a/b/c)"
        out.append(f"bus: {what} left the DBC range in {s['samples']} samples (first at "
                   f"{s['first_at_s']:.4f} s): the wire carried the range's limit instead "
                   "(drive-hil describe shows the ranges)")
    return out


def _criterion(name: str, value: float | None, limit: float) -> dict[str, Any]:
    ok = value is not None and math.isfinite(value) and value <= limit
    return {"name": name, "value": value, "limit": limit if math.isfinite(limit) else None,
            "passed": bool(ok)}


def _loop_wall(emu: EmulatorSummary) -> float:
    return float(emu.get("loop_wall_time_s") or emu.get("wall_time_s") or 0.0)


def frame_counts(emu: EmulatorSummary, ctrl: ControllerSummary | None
                 ) -> tuple[dict[str, Any], dict[str, Any]]:
    """The frames both nodes counted, and the E2E states of every message."""
    c_e2e = ctrl["e2e"] if ctrl is not None else {}
    e2e_all = {**c_e2e, **emu.get("e2e", {})}
    e2e_errors = sum(v.get("WRONGCRC", 0) + v.get("WRONGSEQUENCE", 0) + v.get("REPEATED", 0)
                     for v in e2e_all.values())
    sensor_lost = sum(c_e2e.get(m, {}).get("lost", 0)
                      for m in ("EncoderSample", "PhaseCurrents", "SensorSample"))
    frames = {
        "tx": emu["frames"]["tx"] + (ctrl["frames"]["tx"] if ctrl is not None else 0),
        "rx": emu["frames"]["rx"] + (ctrl["frames"]["rx"] if ctrl is not None else 0),
        "lost": emu["commands"]["lost"] + sensor_lost,
        "late": emu["commands"]["late"],
        "e2e_errors": e2e_errors,
        "incomplete_samples": ctrl["incomplete_samples"] if ctrl is not None else 0,
        "rejected": emu["rx_counters"]["rejected"]
        + (sum(v for k, v in ctrl["rx_rejected"].items() if k != "other_axis")
           if ctrl is not None else 0),
    }
    return frames, e2e_all


def run_criteria(sc: Scenario, emu: EmulatorSummary, measured: dict[str, Any],
                 track: dict[str, Any], est: dict[str, Any], lost: int,
                 miss_rate: float) -> list[dict[str, Any]]:
    """The scenario's pass criteria: the generic ones, then the motor kind's."""
    cr = sc.criteria
    kind = motors.get(sc.motor.kind)
    est_criteria = [_criterion(f"estimate_{name}_rel_error", e["rel_error"],
                               cr.estimate_rel_error) for name, e in est.items()
                    if math.isfinite(cr.estimate_rel_error)]
    if math.isfinite(cr.estimate_rel_error) and not est:
        est_criteria.append(_criterion("estimates_published", None, 0.0))
    criteria = [*est_criteria,
        _criterion("speed_final_error_rpm", track["speed_final_error_rpm"],
                   cr.speed_final_error_rpm),
        *(_criterion(*c) for c in kind.tracking_criteria(sc, track, measured)),
        _criterion("speed_rms_error_rpm", track["speed_rms_error_rpm"], cr.speed_rms_error_rpm),
        _criterion("lost_frames", float(lost), float(cr.lost_frames)),
        _criterion("missing_cycles", float(sc.cycles - emu["cycles"]), 0.0),
        *(_criterion(*c) for c in kind.criteria(sc, track, measured)),
    ]
    if math.isfinite(cr.miss_rate):
        criteria.append(_criterion("miss_rate", miss_rate, cr.miss_rate))
    return criteria


#: the verdict, first in every report.json (full, emulator alone, interrupted, minimal)
VERDICT_KEYS = ("passed", "ended_by", "exit_status", "failed_side", "problems", "not_judged")


def verdict_first(report: dict[str, Any]) -> dict[str, Any]:
    """The report with every key of its schema, the verdict first (None where a kind of
    report has no value: :func:`drive_hil.schema.complete`)."""
    from drive_hil.schema import complete

    return complete(report)


#: how an emulator run ends by the rig's own failure
RIG_ENDINGS = ("rig_overrun", "record_error", "plant_error")


def late_sample_problems(sc: Scenario, emu: EmulatorSummary,
                         ctrl: ControllerSummary | None) -> list[str]:
    """Real time: samples whose answers could not be on time through no fault of the
    controller's. The emulator published them late (``emulator_misses``), or, in a run
    without injected faults, they reached drive-hil's controller late by their kernel
    receive stamps (its cycle monitors' ``late``: the host delivered them late)."""
    if sc.run.mode != "realtime":
        return []
    out = []
    rig_late = int(emu["commands"].get("emulator_misses", 0))
    if rig_late:
        out.append(f"rig: {rig_late} sample(s) published late, their commands missing their "
                   "ticks (emulator.commands.emulator_misses)")
    if ctrl is not None and not sc.faults:
        delivered_late = sum(int(m.get("late", 0)) for m in (ctrl.get("timing") or {}).values()
                             if m.get("cycle_s") == sc.run.control_period_s)
        if delivered_late:
            out.append(f"bus: {delivered_late} sensor frame(s) reached the controller late by "
                       "their kernel receive stamps (controller.timing: the host delivered "
                       "them late)")
    return out


def judged_problems(sc: Scenario, emu: EmulatorSummary, ctrl: ControllerSummary | None,
                    run_problems: list[str], criteria: list[dict[str, Any]],
                    controller_expected: bool) -> tuple[list[str], list[str]]:
    """(problems, not_judged): every line naming its side; after the rig's overrun, what
    would have blamed the controller is not judged."""
    problems = [*run_problems, *problems_of(sc, emu, ctrl, controller_expected),
                *second_senders(sc, emu, ctrl), *saturation_problems(emu),
                *period_problems(sc, emu, ctrl)]
    not_judged: list[str] = []
    if emu.get("exit_reason") in RIG_ENDINGS:
        # the rig could not keep its time step, or its records: what followed is not the
        # controller's
        not_judged = [p for p in problems if side_of(p) == CONTROLLER]
        problems = [p for p in problems if side_of(p) != CONTROLLER]
        not_judged += [f"criterion {c['name']}" for c in criteria if not c["passed"]]
    elif ((late := late_sample_problems(sc, emu, ctrl))
          # a controller process that died or wrote nothing is the controller's, late or not
          and not any(side_of(p) == CONTROLLER for p in run_problems)
          and (ctrl is not None or not controller_expected)
          and (any(side_of(p) == CONTROLLER for p in problems)
               or any(not c["passed"] for c in criteria))):
        # a failure after samples the controller could not answer on time: what would blame
        # the controller is not judged, and the verdict names who was late
        not_judged = [p for p in problems if side_of(p) == CONTROLLER]
        problems = [*late, *(p for p in problems if side_of(p) != CONTROLLER)]
        not_judged += [f"criterion {c['name']}" for c in criteria if not c["passed"]]
    return problems, not_judged


def build_report(
    sc: Scenario,
    bus: str,
    emu: EmulatorSummary,
    ctrl: ControllerSummary | None,
    trace: Trace,
    processes: dict[str, int | None],
    wall_time_s: float,
    problems: list[str],
    controller_expected: bool = True,
) -> dict[str, Any]:
    """The report of a run: ``problems`` are the run's own lines (a signal, a wall timeout, a
    process that died), each naming its side; how the nodes ended is added here."""
    track = tracking(sc, trace)
    frames, e2e_all = frame_counts(emu, ctrl)
    cycles = max(1, emu["cycles"])
    misses = emu["commands"].get("deadline_misses", emu["commands"]["late"])
    cr = sc.criteria
    kind = motors.get(sc.motor.kind)
    est = estimates(sc, emu.get("estimates_series", {}), trace)
    measured = kind.measures(sc, trace)  # the kind's own measures (the SRM's torque_ripple)
    criteria = run_criteria(sc, emu, measured, track, est, frames["lost"], misses / cycles)
    problems, not_judged = judged_problems(sc, emu, ctrl, problems, criteria,
                                           controller_expected)
    safe_ok = cr.safe_state_allowed or not emu["safe_state"]["entered"]
    passed = all(c["passed"] for c in criteria) and not problems and safe_ok
    from drive_hil.describe import datasheet

    return {
        "scenario": sc.name,
        "scenario_file": sc.source,
        "provenance": provenance(sc),
        "datasheet": datasheet(sc),
        "description": sc.description,
        "motor": sc.motor.kind,
        "mode": sc.run.mode,
        "bus": bus,
        "control_period_s": sc.run.control_period_s,
        "sim_time_s": emu["sim_time_s"],
        "wall_time_s": round(wall_time_s, 3),
        # simulated time over the loop's wall time (start-up and the floor apart)
        "realtime_factor": round(emu["sim_time_s"] / _loop_wall(emu), 4)
        if _loop_wall(emu) > 0 else None,
        "cycles": emu["cycles"],
        "processes": processes,
        "frames": frames,
        "tracking": track,
        **measured,
        "estimates": est,
        "latency_us": {k: emu["latency_us"][k] for k in ("p50", "p99", "max")},
        "latency_histogram": emu["latency_histogram"],
        **({"tick_jitter_us": emu["tick_jitter_us"], "tick_misses": emu["tick_misses"],
            "emulator_late_ticks": emu.get("emulator_late_ticks", emu["tick_misses"]),
            "controller_late_commands": emu["commands"]["late"]}
           if "tick_jitter_us" in emu else {}),
        "deadline_misses": misses,
        "miss_rate": misses / cycles,
        "controller_compute_us": ctrl["compute_us"] if ctrl is not None else None,
        "timing": {"emulator": emu["timing"],
                   "controller": ctrl["timing"] if ctrl is not None else {},
                   "compute_overruns": ctrl["compute_overruns"] if ctrl is not None else 0},
        "faults": fault_table(sc.faults, emu, ctrl),
        "events": emu.get("events", []),
        "e2e": e2e_all,
        "safe_state": emu["safe_state"],
        "emulator": {k: v for k, v in emu.items() if k != "estimates_series"},
        "controller": ctrl,
        "problems": problems,
        "not_judged": not_judged,
        "failed_side": None if passed else failed_side(problems),
        "criteria": criteria,
        "passed": bool(passed),
    }


def failed_side(problems: list[str]) -> str:
    """The side a failed run names: the rig's first (its lateness explains the rest), then
    the bus's, else the controller's (criteria fail on the controller's control)."""
    sides = {side_of(p) for p in problems}
    for side in (RIG, BUS):
        if side in sides:
            return side
    return CONTROLLER


def exit_status(report: dict[str, Any], signum: int | None = None) -> int:
    """0 passed, 1 a controller's failure, 3 the rig's (or the bus's), 128 + n a signal."""
    if signum is not None:
        return 128 + signum
    if report.get("passed"):
        return 0
    return RIG_EXIT if report.get("failed_side") in (RIG, BUS) else 1
