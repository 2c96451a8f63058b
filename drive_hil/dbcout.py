"""``drive-hil dbc [--scenario S] [-o FILE]``: the wire contract with a scenario's true cycle
times, for tools that read them from the DBC (cantools, generated C macros, canmatrix, CANoe).

The standard attribute ``GenMsgCycleTime`` holds whole milliseconds: a message whose period
is a whole number of milliseconds gets it there; one whose period is not (the seed's 0.1 ms)
gets 0 there (no cycle, rather than a wrong 1 ms) and the exact value in drive-hil's
``GenMsgCycleTimeUs`` (integer microseconds), which every periodic message carries. The rest
of the file is the shipped DBC, byte for byte.
"""

from __future__ import annotations

import re
from pathlib import Path

from drive_hil import motors
from drive_hil.config import Scenario
from drive_hil.errors import ConfigError
from drive_hil.wire.protocol import default_dbc_path, load_database


def frame_periods(sc: Scenario, sent_only: bool = False) -> dict[str, float]:
    """The period of every periodic frame of the scenario's wire contract [s]; with
    ``sent_only`` without ControllerEstimates when the scenario's control stage publishes
    none (its motor kind decides: PMSM with every estimator off, SRM with a known model)."""
    cp = sc.run.control_period_s
    sensors = (("SensorSample",) if sc.run.frame_format == "fd"
               else ("EncoderSample", "PhaseCurrents"))
    periods = {"VoltageCommand": cp, **dict.fromkeys(sensors, cp),
               "EmulatorStatus": sc.run.status_period_s,
               "EmulatorTiming": sc.run.status_period_s,
               "ControllerEstimates": sc.controller.estimate.publish_period_s}
    if sent_only and not motors.get(sc.motor.kind).make_stage(sc).publishes:
        del periods["ControllerEstimates"]
    return periods


def _set(text: str, attr: str, frame_id: int, value: int) -> str:
    line = f'BA_ "{attr}" BO_ {frame_id} {value};'
    pattern = re.compile(rf'^BA_ "{attr}" BO_ {frame_id} -?\d+;$', re.MULTILINE)
    if pattern.search(text):
        return pattern.sub(line, text)
    anchor = re.compile(r"^BA_ ", re.MULTILINE).search(text)
    if anchor is None:
        raise ConfigError("the DBC has no attribute assignments to extend")
    return text[:anchor.start()] + line + "\n" + text[anchor.start():]


def dbc_for(sc: Scenario) -> str:
    """The scenario's wire contract (classic or FD) with its cycle times."""
    path = default_dbc_path(sc.run.frame_format)
    db = load_database(path)
    text = Path(path).read_text()
    for name, period in frame_periods(sc).items():
        msg = db.get_message_by_name(name)
        us = round(period * 1e6)
        whole_ms = us % 1000 == 0 and 0 < us // 1000 <= 65535
        text = _set(text, "GenMsgCycleTime", msg.frame_id, us // 1000 if whole_ms else 0)
        text = _set(text, "GenMsgCycleTimeUs", msg.frame_id, us)
    return text


def write_dbc(sc: Scenario | None, out: str | None) -> str:
    """The DBC (with ``sc``'s cycle times; None: the shipped classic DBC as it is), written
    to ``out``; returns the text when ``out`` is None, else ""."""
    if sc is None:
        path = default_dbc_path()
        load_database(path)  # a file that is not a DBC (DRIVE_HIL_DBC) is refused, not copied
        text = path.read_text()
    else:
        text = dbc_for(sc)
    if out is None:
        return text
    try:
        Path(out).write_text(text)
    except OSError as exc:
        raise ConfigError(f"-o {out}: cannot write it: {exc.strerror or exc}") from exc
    return ""
