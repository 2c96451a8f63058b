"""The JSON Schema of report.json (``drive-hil schema report``), versioned.

Every kind of report (``drive-hil run``, ``drive-hil emulator --report``, interrupted,
minimal, ``drive_hil.api.run_in_process``) has the same top-level keys, the verdict first:
:func:`complete` fills those a kind has no value for with ``null``. The nodes' summaries are
checked against their TypedDicts (drive_hil.summaries), turned into schemas here, so that the
schema and the typed code cannot drift apart. docs/report.md explains each key.
"""

from __future__ import annotations

import types
import typing
from typing import Any, NotRequired, Union, get_args, get_origin, get_type_hints

from drive_hil.summaries import ControllerSummary, EmulatorSummary

__all__ = ["REPORT_KEYS", "SCHEMA_VERSION", "complete", "report_schema"]

#: bumped when a key is removed or changes its meaning (new keys keep the version)
SCHEMA_VERSION = 1

_NUM: dict[str, Any] = {"type": ["number", "null"]}  # strict JSON: a non-finite float is null
_INT: dict[str, Any] = {"type": ["integer", "null"]}
_STR: dict[str, Any] = {"type": ["string", "null"]}
_BOOL: dict[str, Any] = {"type": ["boolean", "null"]}
_OBJ: dict[str, Any] = {"type": ["object", "null"]}
_STRS: dict[str, Any] = {"type": ["array", "null"], "items": {"type": "string"}}


def nullable(schema: dict[str, Any]) -> dict[str, Any]:
    return {"anyOf": [schema, {"type": "null"}]}


def of_type(tp: Any) -> dict[str, Any]:
    """The JSON Schema of a value of Python type ``tp`` as the report writes it."""
    if tp is Any or tp is object:
        return {}
    origin = get_origin(tp)
    if origin is NotRequired:
        return of_type(get_args(tp)[0])
    if origin in (Union, types.UnionType):
        args = [a for a in get_args(tp) if a is not type(None)]
        inner = of_type(args[0]) if len(args) == 1 else {"anyOf": [of_type(a) for a in args]}
        return nullable(inner) if len(args) < len(get_args(tp)) else inner
    if origin is typing.Literal:
        return {"enum": list(get_args(tp))}
    if origin is list or origin is tuple:
        (item, *_) = get_args(tp) or (Any,)
        return {"type": "array", "items": of_type(item)}
    if origin is dict:
        _, value = get_args(tp) or (str, Any)
        return {"type": "object", "additionalProperties": of_type(value)}
    if isinstance(tp, type) and typing.is_typeddict(tp):
        return typed_dict(tp)
    simple = {bool: "boolean", int: "integer", float: "number", str: "string"}
    if tp in simple:
        return {"type": ["number", "null"]} if tp is float else {"type": simple[tp]}
    raise TypeError(f"no JSON Schema for {tp!r}")


def typed_dict(td: Any) -> dict[str, Any]:
    """A TypedDict as an object schema: its keys and no other, NotRequired ones optional."""
    hints = get_type_hints(td, include_extras=True)
    # (NotRequired read off the hints: under postponed annotations __required_keys__ has
    # every key)
    return {"type": "object", "additionalProperties": False,
            "properties": {k: of_type(v) for k, v in hints.items()},
            "required": sorted(k for k, v in hints.items() if get_origin(v) is not NotRequired)}


_CRITERION = {"type": "object", "required": ["name", "value", "limit", "passed"],
              "properties": {"name": {"type": "string"}, "value": _NUM, "limit": _NUM,
                             "passed": {"type": "boolean"}}}
_FAULT = {"type": "object", "required": ["kind", "target", "start_s", "end_s", "injected",
                                         "detected"],
          "properties": {"kind": {"type": "string"}, "target": {"type": "string"},
                         "start_s": _NUM, "end_s": _NUM, "injected": {"type": "integer"},
                         "detected": _INT, "direction": {"enum": ["sensor", "command"]},
                         "controller_reaction": {"type": "object"}}}

#: every top-level key, in the order a report lists them (the verdict first)
REPORT_KEYS: dict[str, dict[str, Any]] = {
    "passed": {"type": "boolean"},
    "ended_by": {"type": "string"},
    "exit_status": _INT,
    "failed_side": {"enum": ["rig", "bus", "controller", None]},
    "problems": {"type": "array", "items": {"type": "string"}},
    "not_judged": _STRS,
    "schema_version": {"const": SCHEMA_VERSION},
    "scenario": {"type": "string"},
    "scenario_file": _STR,
    "provenance": _OBJ,
    "datasheet": _OBJ,
    "description": _STR,
    "motor": _STR,
    "mode": {"enum": ["lockstep", "realtime", None]},
    "bus": _STR,
    "control_period_s": _NUM,
    "sim_time_s": _NUM,
    "wall_time_s": _NUM,
    "realtime_factor": _NUM,
    "cycles": _INT,
    "processes": {"type": ["object", "null"], "additionalProperties": _INT},
    "frames": _OBJ,
    "tracking": _OBJ,
    "torque_ripple": _NUM,
    "estimates": _OBJ,
    "latency_us": _OBJ,
    "latency_histogram": _OBJ,
    "tick_jitter_us": _OBJ,
    "tick_misses": _INT,
    "emulator_late_ticks": _INT,
    "controller_late_commands": _INT,
    "deadline_misses": _INT,
    "miss_rate": _NUM,
    "controller_compute_us": _OBJ,
    "timing": _OBJ,
    "faults": {"type": ["array", "null"], "items": _FAULT},
    "events": {"type": ["array", "null"], "items": {"type": "object"}},
    "e2e": _OBJ,
    "safe_state": _OBJ,
    "emulator": nullable(of_type(EmulatorSummary)),
    "controller": nullable(of_type(ControllerSummary)),
    "criteria": {"type": ["array", "null"], "items": _CRITERION},
    "log_file": _STR,
    "log_frames": _INT,
    "record_error": _STR,
    "report_written": _BOOL,
    "plots": _STRS,
    "run_peak_rss_mib": _NUM,
    "in_process": _BOOL,
}


def report_schema() -> dict[str, Any]:
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "$id": f"https://drive-hil.invalid/schemas/report-{SCHEMA_VERSION}.json",
        "title": "drive-hil report.json",
        "description": "One run's verdict and measurements (docs/report.md).",
        "type": "object",
        "additionalProperties": False,
        "required": list(REPORT_KEYS),
        "properties": REPORT_KEYS,
    }


def complete(report: dict[str, Any]) -> dict[str, Any]:
    """``report`` with every top-level key, in :data:`REPORT_KEYS` order: ``null`` where this
    kind of report has no value (a minimal report has no criteria, a lockstep run no tick
    jitter); a key the schema lacks goes last (the schema test fails on it)."""
    full = {k: report.get(k) for k in REPORT_KEYS}
    full["schema_version"] = SCHEMA_VERSION
    return full | {k: v for k, v in report.items() if k not in REPORT_KEYS}
