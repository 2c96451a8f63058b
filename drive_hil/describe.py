"""``drive-hil describe SCENARIO``: the datasheet a controller written from the DBC needs.

The resolved motor, inverter, sensor and timing parameters with their units, the frame
periods, the conventions (angle zero, axes, transforms, what the wire's signals mean) and the
wire's ranges beside the trips, for one scenario. The same block is report.json's
``datasheet``; ``--markdown`` writes the page docs/datasheets/ holds per motor.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from drive_hil import motors
from drive_hil.config import Scenario
from drive_hil.dbcout import frame_periods
from drive_hil.units import RPM
from drive_hil.wire.protocol import Protocol, default_dbc_path

GENERIC_CONVENTIONS = {
    "voltage_reference": "Voltage_a/b/c are phase voltages against the winding's star point "
                         "(PMSM) or across each phase (SRM), within the DBC range; the "
                         "inverter drops a PMSM command's zero sequence and limits its space "
                         "vector to v_dc / sqrt 3 (linear space-vector modulation)",
    "angle": "RotorAngle is the mechanical angle in [0, 2 pi), truncated to the encoder's last "
             "full count (the best estimate adds half a count); RotorSpeed is mechanical",
    "sample": "the emulator samples at the start of period k and sends SampleSeq = k mod 4096; "
              "a command answers one sample (AnswersSeq) and is applied for the next period",
    "e2e": "AUTOSAR E2E profile 1 on every frame: CRC-8 SAE J1850 in byte 0 over both bytes "
           "of the data id (the CAN ID with its node bits) and bytes 1..n-1, counter 0..14 in "
           "the low nibble of byte 1",
    "node_id": "the three lowest CAN ID bits are the axis (run.axis): axis n sends ID + n",
}


def _signal(p: Protocol, message: str, name: str) -> dict[str, Any]:
    s = p.signal(message, name)
    return {"min": s["minimum"], "max": s["maximum"], "resolution": s["scale"],
            "unit": s["unit"]}


def datasheet(sc: Scenario) -> dict[str, Any]:
    kind = motors.get(sc.motor.kind)
    p = Protocol(sc.run.axis, frame_format=sc.run.frame_format)
    params = dataclasses.asdict(sc.motor.params)
    parameters = []
    for name, value in params.items():
        symbol, unit, meaning = kind.units.get(name, ("", "", ""))
        parameters.append({"name": name, "symbol": symbol, "value": value, "unit": unit,
                           "meaning": meaning})
    model = sc.controller_model()
    model_d = (dataclasses.asdict(model) if dataclasses.is_dataclass(model)
               and not isinstance(model, type) else None)
    sensor = p.encoder.name
    speed = _signal(p, sensor, "RotorSpeed")
    current = _signal(p, p.currents.name, "Current_a")
    volt = _signal(p, p.COMMAND, "Voltage_a")
    periods = frame_periods(sc, sent_only=True)
    ids = {name: hex(fid) for name, fid in sorted(p.by_id_name.items(), key=lambda x: x[1])}
    sheet: dict[str, Any] = {
        "scenario": sc.name,
        "description": sc.description,
        "motor": {"kind": kind.name, "description": kind.description,
                  "parameters": parameters, "plant_variables": kind.variables(sc)},
        "controller_model": model_d if model_d != params else "the plant's own parameters",
        "reference": dataclasses.asdict(sc.reference),
        "load": dataclasses.asdict(sc.load),
        "inverter": {
            "v_dc_v": sc.plant.v_dc,
            "command_range_v": [volt["min"], volt["max"]],
            "command_resolution_v": volt["resolution"],
            "trip_current_a": sc.plant.max_current_a,
            "trip_speed_rpm": sc.plant.max_speed_rpm,
            # OutputEnable = 0 and the safe state: "open" (every switch off) or "short"
            "outputs_off": sc.plant.safe_state,
            "dead_time_s": sc.inverter.dead_time_s,
            "pwm_hz": sc.inverter.pwm_hz,
            "v_switch_drop_v": sc.inverter.v_switch_drop,
            "v_diode_drop_v": sc.inverter.v_diode_drop,
        },
        "sensors": {
            "encoder_counts_per_turn": p.encoder_counts,
            "angle_resolution_rad": p.angle_resolution,
            "speed_range_rad_s": [speed["min"], speed["max"]],
            "speed_range_rpm": [round(speed["min"] / RPM, 1), round(speed["max"] / RPM, 1)],
            "speed_resolution_rad_s": speed["resolution"],
            "current_range_a": [current["min"], current["max"]],
            "current_resolution_a": current["resolution"],
        },
        "timing": {
            "mode": sc.run.mode,
            "control_period_s": sc.run.control_period_s,
            "frame_periods_s": periods,
            "startup_timeout_s": sc.run.startup_timeout_s,
            "watchdog_periods": sc.run.watchdog_periods,
            "peer_timeout_s": sc.run.peer_timeout_s,
            **({"command_timeout_s": sc.run.command_timeout_s}
               if sc.run.mode == "lockstep" else {}),
        },
        "wire": {"frame_format": sc.run.frame_format,
                 "dbc": default_dbc_path(sc.run.frame_format).name,
                 "axis": sc.run.axis, "ids": ids,
                 **({"bitrate": sc.run.bitrate, "data_bitrate": sc.run.data_bitrate}
                    if sc.run.frame_format == "fd" else {"bitrate": sc.run.bitrate})},
        "conventions": {**GENERIC_CONVENTIONS, **kind.conventions},
        "wire_vs_trips": wire_vs_trips(sc),
    }
    return sheet


def wire_vs_trips(sc: Scenario) -> list[str]:
    """Where a trip lies beyond what the wire can carry: the signal saturates on the wire
    before the trip (counted as ``sensor_saturation`` in the report when it happens)."""
    p = Protocol(sc.run.axis, frame_format=sc.run.frame_format)
    out = []
    w_max = p.encoder.limits["RotorSpeed"][1]
    if sc.plant.max_speed_rpm * RPM > w_max:
        out.append(f"RotorSpeed carries at most {w_max / RPM:.0f} rpm ({w_max} rad/s); the "
                   f"over-speed trip is {sc.plant.max_speed_rpm:g} rpm: above "
                   f"{w_max / RPM:.0f} rpm the speed saturates on the wire")
    i_max = p.currents.limits["Current_a"][1]
    if sc.plant.max_current_a > i_max:
        out.append(f"Current_a/b/c carry at most {i_max} A; the over-current trip is "
                   f"{sc.plant.max_current_a:g} A: above {i_max} A the currents saturate on "
                   "the wire")
    return out


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.6g}" if math.isfinite(v) else str(v)
    if isinstance(v, list):
        return " .. ".join(_fmt(x) for x in v)
    return str(v)


def as_text(sheet: dict[str, Any]) -> str:
    lines = [f"{sheet['scenario']}: {sheet['description']}", "",
             f"motor: {sheet['motor']['kind']} ({sheet['motor']['description']})"]
    for v in sheet["motor"].get("plant_variables") or []:  # an FMU's own
        lines.append(f"  variable {v['name']}: {v['causality']} {v['type']} "
                     f"{v['unit']} {v['description']}".rstrip())
    for prm in sheet["motor"]["parameters"]:
        sym = f" {prm['symbol']}" if prm["symbol"] and prm["symbol"] != prm["name"] else ""
        lines.append(f"  {prm['name']:<8}{sym:<10} {_fmt(prm['value']):>12} {prm['unit']:<10}"
                     f" {prm['meaning']}")
    lines.append(f"controller model: {_fmt(sheet['controller_model'])}")
    for section in ("reference", "load", "inverter", "sensors", "timing", "wire"):
        lines.append(f"{section}:")
        for k, v in sheet[section].items():
            if isinstance(v, dict):
                lines.append(f"  {k}: " + ", ".join(f"{a} {_fmt(b)}" for a, b in v.items()))
            else:
                lines.append(f"  {k}: {_fmt(v)}")
    lines.append("conventions:")
    lines += [f"  {k}: {v}" for k, v in sheet["conventions"].items()]
    if sheet["wire_vs_trips"]:
        lines.append("wire against the trips:")
        lines += [f"  {w}" for w in sheet["wire_vs_trips"]]
    return "\n".join(lines) + "\n"


def as_markdown(sheet: dict[str, Any]) -> str:
    out = [f"# Datasheet: {sheet['motor']['kind']} ({sheet['scenario']})", "",
           "Generated by `drive-hil describe " + sheet["scenario"] + " --markdown`; the same "
           "block is report.json's `datasheet`.", "", sheet["description"], "",
           "## Motor", "", "| parameter | symbol | value | unit | meaning |",
           "|---|---|---|---|---|"]
    out += [f"| `{p['name']}` | {p['symbol']} | {_fmt(p['value'])} | {p['unit']} | "
            f"{p['meaning']} |" for p in sheet["motor"]["parameters"]]
    out += ["", f"Controller model: {_fmt(sheet['controller_model'])}."]
    for section in ("reference", "load", "inverter", "sensors", "timing", "wire"):
        out += ["", f"## {section.capitalize()}", "", "| key | value |", "|---|---|"]
        for k, v in sheet[section].items():
            if isinstance(v, dict):
                v = ", ".join(f"{a} {_fmt(b)}" for a, b in v.items())
            out.append(f"| `{k}` | {_fmt(v)} |")
    out += ["", "## Conventions", ""]
    out += [f"- **{k}**: {v}" for k, v in sheet["conventions"].items()]
    if sheet["wire_vs_trips"]:
        out += ["", "## The wire against the trips", ""]
        out += [f"- {w}" for w in sheet["wire_vs_trips"]]
    return "\n".join(out) + "\n"
