"""Scenario files: TOML with a strict schema, dotted ``--set`` overrides.

Every table and key is declared as a frozen dataclass (:mod:`drive_hil.config`; the motor's
table is its kind's parameter dataclass, found in the motor registry); an unknown key, a wrong
type or an out-of-range value is a :class:`ConfigError` naming the key. ``--set a.b=VALUE``
takes a TOML value (``--set run.duration_s=0.5``, ``--set load.kind="step"``); a bare word that
is not valid TOML is taken as a string (``--set load.kind=step``).
"""

from __future__ import annotations

import dataclasses
import difflib
import importlib.resources
import math
import tomllib
import types
import typing
from collections.abc import Callable
from pathlib import Path
from typing import Any

from drive_hil import motors
from drive_hil.config import ControllerConfig, CriteriaConfig, MotorConfig, Scenario
from drive_hil.errors import ConfigError, did_you_mean
from drive_hil.faults import WIRE_FAULTS, validate_faults
from drive_hil.units import RPM
from drive_hil.wire.protocol import Protocol

__all__ = ["Scenario", "apply_overrides", "load_scenario", "scenario_from_dict"]


# ------------------------------------------------------------------------------- loading


def _type_name(t: Any) -> str:
    return getattr(t, "__name__", str(t))


def _convert(value: Any, typ: Any, path: str) -> Any:
    origin = typing.get_origin(typ)
    if origin is tuple:
        (item,) = typing.get_args(typ)[:1]
        if not isinstance(value, list):
            raise ConfigError(f"{path}: expected an array of tables ([[{path}]])")
        return tuple(_convert(v, item, f"{path}[{i}]") for i, v in enumerate(value))
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(typ) if a is not type(None)]
        if value is None:
            return None
        return _convert(value, args[0], path)
    if dataclasses.is_dataclass(typ):
        if not isinstance(value, dict):
            raise ConfigError(f"{path}: expected a table, got {value!r}")
        return _build(typ, value, path)
    if typ is Any:
        return value
    if typ not in _SCALARS:
        raise ConfigError(f"{path}: unsupported type {_type_name(typ)}")  # pragma: no cover
    accepts, expected, make = _SCALARS[typ]
    if not accepts(value):
        raise ConfigError(f"{path}: expected {expected}, got {value!r}")
    return make(value)


#: a TOML scalar type -> (accepts the value, what was expected, the value as that type);
#: booleans are not numbers here, though Python counts them as ints
_SCALARS: dict[Any, tuple[Callable[[Any], bool], str, Callable[[Any], Any]]] = {
    float: (lambda v: isinstance(v, int | float) and not isinstance(v, bool), "a number", float),
    int: (lambda v: isinstance(v, int) and not isinstance(v, bool), "an integer", int),
    bool: (lambda v: isinstance(v, bool), "true or false", bool),
    str: (lambda v: isinstance(v, str), "a string", str),
}


def _check(value: Any, meta: Any, path: str) -> None:
    if "choices" in meta and value not in meta["choices"]:
        raise ConfigError(f"{path}: {value!r} is not one of {', '.join(meta['choices'])}")
    if isinstance(value, int | float) and not isinstance(value, bool):
        if isinstance(value, float) and math.isnan(value):
            raise ConfigError(f"{path}: NaN is not a value")
        if isinstance(value, float) and math.isinf(value) and not meta.get("unbounded"):
            raise ConfigError(f"{path}: must be a finite number, got {value}")
        lo = meta.get("min")
        if lo is not None and (value < lo or (meta.get("exclusive") and value == lo)):
            rel = ">" if meta.get("exclusive") else ">="
            raise ConfigError(f"{path}: must be {rel} {lo}, got {value!r}")
        hi = meta.get("max")
        if hi is not None and value > hi:
            raise ConfigError(f"{path}: must be <= {hi}, got {value!r}")


def _build(cls: Any, data: dict[str, Any], prefix: str) -> Any:
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if not f.metadata.get("internal")}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        where = f"[{prefix}]" if prefix else "top level"
        raise ConfigError(
            f"unknown key {', '.join(unknown)} in {where}; {did_you_mean(unknown[0], fields)}"
            f"known: {', '.join(sorted(fields))}"
        )
    kwargs = {}
    for name, value in data.items():
        path = f"{prefix}.{name}" if prefix else name
        v = _convert(value, hints[name], path)
        _check(v, fields[name].metadata, path)
        kwargs[name] = v
    return cls(**kwargs)


def parse_override(item: str) -> tuple[list[str], Any]:
    key, eq, text = item.partition("=")
    key = key.strip()
    if not eq or not key or any(not part for part in key.split(".")):
        raise ConfigError(f"bad --set {item!r}: expected dotted.key=VALUE")
    try:
        value = tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        value = text.strip()
    return key.split("."), value


def apply_overrides(data: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    for item in overrides:
        keys, value = parse_override(item)
        node = data
        for k in keys[:-1]:
            nxt = node.setdefault(k, {})
            if not isinstance(nxt, dict):
                raise ConfigError(f"--set {item}: {k} is not a table")
            node = nxt
        node[keys[-1]] = value
    return data


def packaged_scenarios() -> dict[str, Path]:
    """The scenarios shipped inside the package, by name (the repository's scenarios/)."""
    folder = Path(str(importlib.resources.files("drive_hil") / "data" / "scenarios"))
    return {p.stem: p for p in sorted(folder.glob("*.toml"))}


def resolve_scenario(name_or_path: str | Path) -> Path:
    """A scenario file: the path if it exists, else the packaged scenario of that name
    (``pmsm_seed`` or ``pmsm_seed.toml``), from any folder."""
    p = Path(name_or_path)
    if p.exists():
        return p
    packaged = packaged_scenarios()
    stem = p.name[:-5] if p.name.endswith(".toml") else p.name
    if p.parent in (Path("."), Path("scenarios")) and stem in packaged:
        return packaged[stem]
    close = difflib.get_close_matches(stem, packaged, n=1)
    hint = (f"did you mean {close[0]}?" if close
            else f"packaged: {', '.join(packaged)}")
    raise ConfigError(f"no scenario file {str(name_or_path)!r} and no packaged scenario of "
                      f"that name; {hint}")


def load_scenario(path: str | Path, overrides: list[str] | None = None) -> Scenario:
    p = resolve_scenario(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"cannot read scenario {p}: {exc.strerror or exc}") from exc
    except UnicodeDecodeError as exc:
        raise ConfigError(f"scenario {p} is not UTF-8 text: {exc.reason} at byte "
                          f"{exc.start}") from exc
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"scenario {p} is not valid TOML: {exc}") from exc
    data.setdefault("name", p.stem)
    apply_overrides(data, overrides or [])
    return dataclasses.replace(scenario_from_dict(data), source=str(p),
                               overrides=tuple(overrides or ()))


def scenario_from_dict(data: dict[str, Any]) -> Scenario:
    """A validated :class:`Scenario` from a TOML-shaped dict (overrides already applied).
    ``[controller]`` and ``[criteria]`` hold the shared keys and the motor kind's own: each
    key goes to the table that declares it (``MotorKind.controller_table``,
    ``criteria_table``)."""
    data = dict(data)
    motor_data = data.pop("motor", {})
    if not isinstance(motor_data, dict):
        raise ConfigError(f"motor: expected a table, got {motor_data!r}")
    motor = _motor(motor_data)
    kind = motors.get(motor.kind)
    controller = data.get("controller", {})
    model_data = None
    if isinstance(controller, dict) and "model" in controller:
        controller = dict(controller)
        model_data = controller.pop("model")
    data["controller"], own_controller = _split(ControllerConfig, kind.controller_table,
                                                controller, "controller")
    data["criteria"], own_criteria = _split(CriteriaConfig, kind.criteria_table,
                                            data.get("criteria", {}), "criteria")
    sc = _build(Scenario, data, "")
    model = None
    if model_data is not None:
        model = kind.params_from(_table(motor.kind, model_data, "controller.model"),
                                 "controller.model")
    sc = dataclasses.replace(
        sc, motor=motor,
        controller=dataclasses.replace(sc.controller, model=model, settings=_own(
            kind.controller_table, own_controller, "controller")),
        criteria=dataclasses.replace(sc.criteria, settings=_own(
            kind.criteria_table, own_criteria, "criteria")))
    _cross_check(sc)
    return sc


def _public_fields(cls: Any) -> dict[str, Any]:
    return {f.name: f for f in dataclasses.fields(cls) if not f.metadata.get("internal")}


def _split(shared: Any, own: Any, data: Any, prefix: str) -> tuple[Any, dict[str, Any]]:
    """A TOML table's keys between the shared table and the motor kind's own (``own`` may
    be None); a sub-table both declare is split the same way. Unknown keys are one error
    naming every known key."""
    if not isinstance(data, dict):
        return data, {}  # _build says what is wrong with it
    shared_f = _public_fields(shared)
    own_f = _public_fields(own) if own is not None else {}
    mine: dict[str, Any] = {}
    theirs: dict[str, Any] = {}
    unknown = sorted(k for k in data if k not in shared_f and k not in own_f)
    if unknown:
        known = {**shared_f, **own_f}
        raise ConfigError(f"unknown key {', '.join(unknown)} in [{prefix}]; "
                          f"{did_you_mean(unknown[0], known)}"
                          f"known: {', '.join(sorted(known))}")
    for k, v in data.items():
        if k in shared_f and k in own_f and isinstance(v, dict):
            mine[k], theirs[k] = _split(typing.get_type_hints(shared)[k],
                                        typing.get_type_hints(own)[k], v, f"{prefix}.{k}")
        elif k in own_f:
            theirs[k] = v
        else:
            mine[k] = v
    return mine, theirs


def _own(table: type | None, data: dict[str, Any], prefix: str) -> Any:
    """The motor kind's own table, with its defaults where the scenario is silent."""
    return _build(table, data, prefix) if table is not None else None


def _table(kind: str, value: Any, path: str) -> Any:
    if not isinstance(value, dict):
        raise ConfigError(f"{path}: expected a table, got {value!r}")
    try:
        return _build(motors.get(kind).table, value, path)
    except (TypeError, ValueError) as exc:  # the parameter dataclass's own checks
        raise ConfigError(f"{path}: {exc}") from exc


def _motor(data: dict[str, Any]) -> MotorConfig:
    """``[motor]``: ``kind`` and one ``[motor.<kind>]`` table per kind, each validated by its
    kind's table dataclass; the selected kind's becomes the parameters."""
    known = motors.names()
    kind = data.get("kind", MotorConfig.kind)
    if not isinstance(kind, str) or kind not in known:
        raise ConfigError(f"motor.kind: {kind!r} is not one of {', '.join(known)}")
    tables = {}
    for key, value in data.items():
        if key == "kind":
            continue
        if key not in known:
            raise ConfigError(f"unknown key {key} in [motor]; known: kind, {', '.join(known)}")
        tables[key] = _table(key, value, f"motor.{key}")
    mk = motors.get(kind)
    table = tables.get(kind) or mk.table()
    params = mk.params_from(table, f"motor.{kind}")
    for other, t in tables.items():  # every table given must be a valid machine
        motors.get(other).params_from(t, f"motor.{other}")
    return MotorConfig(kind=kind, params=params)


def _cross_check(sc: Scenario) -> None:
    r = sc.run
    proto = Protocol(r.axis, frame_format=r.frame_format)
    modulo = proto.seq_modulo
    # a trip beyond what the wire carries would let the controller see a clipped value
    # while the plant runs on: refused (the wire's ranges: drive-hil describe)
    w_wire = proto.encoder.limits["RotorSpeed"][1]
    if sc.plant.max_speed_rpm * RPM > w_wire + 1e-9:
        raise ConfigError(f"plant.max_speed_rpm {sc.plant.max_speed_rpm:g} is beyond what "
                          f"RotorSpeed carries ({w_wire / RPM:.0f} rpm): lower the trip")
    i_wire = proto.currents.limits["Current_a"][1]
    if sc.plant.max_current_a > i_wire + 1e-9:
        raise ConfigError(f"plant.max_current_a {sc.plant.max_current_a:g} is beyond what "
                          f"Current_a/b/c carry ({i_wire:g} A): lower the trip")
    # nothing clipped silently: every command the inverter can apply, the DC link and the
    # run's times must fit the wire (drive-hil describe lists its ranges)
    u_wire = proto.command.limits["Voltage_a"][1]
    peak_of = motors.get(sc.motor.kind).max_phase_voltage
    u_peak = peak_of(sc.plant.v_dc) if peak_of is not None else 0.0
    if u_peak > u_wire + 1e-9:
        raise ConfigError(f"plant.v_dc {sc.plant.v_dc:g}: its phase voltages reach "
                          f"{u_peak:.1f} V, beyond what Voltage_a/b/c carry ({u_wire:g} V); "
                          "lower v_dc")
    if "DcLinkVoltage" in proto.encoder.limits:
        v_wire = proto.encoder.limits["DcLinkVoltage"][1]
        if sc.plant.v_dc > v_wire + 1e-9:
            raise ConfigError(f"plant.v_dc {sc.plant.v_dc:g} is beyond what DcLinkVoltage "
                              f"carries ({v_wire:g} V)")
    inv = sc.inverter
    if inv.dead_time_s * inv.pwm_hz >= 0.5:
        raise ConfigError(f"inverter.dead_time_s {inv.dead_time_s:g} is half a PWM period "
                          f"or more at inverter.pwm_hz {inv.pwm_hz:g}")
    if inv.dead_time_s > 0 and not motors.get(sc.motor.kind).dead_time:
        raise ConfigError(f"inverter.dead_time_s: the {sc.motor.kind} motor's bridge has no "
                          "dead time (each leg is one switch and one diode); leave it 0")
    for msg, signal in ((proto.status, "SimTime"), (proto.encoder, "SampleTime")):
        if signal in msg.limits and r.duration_s > msg.limits[signal][1] + 1e-9:
            raise ConfigError(f"run.duration_s {r.duration_s:g} is beyond what {signal} "
                              f"carries ({msg.limits[signal][1]:g} s): split the run")
    for f in sc.faults:  # a wire fault's message must exist in this scenario's contract
        if (f.kind in WIRE_FAULTS and f.target not in ("sensor", "command")
                and f.target not in proto.by_id_name):
            raise ConfigError(f"faults: target {f.target} is not a frame of the "
                              f"{r.frame_format} wire contract ({', '.join(proto.by_id_name)})")
    if r.watchdog_periods * 2 >= modulo:
        raise ConfigError(f"run.watchdog_periods must stay below {modulo // 2} (the sequence "
                          f"numbers count modulo {modulo})")
    if r.status_period_s < r.control_period_s:
        raise ConfigError("run.status_period_s must be at least run.control_period_s")
    if sc.cycles > 50_000_000:
        raise ConfigError("run.duration_s / run.control_period_s exceeds 50 million cycles")
    suffix = Path(r.log_file).suffix.lower()
    if suffix not in (".blf", ".asc", ".log", ".mf4", ".csv", ".trc"):
        raise ConfigError(f"run.log_file: unsupported log format {suffix!r} (blf, asc, log, mf4)")
    kind = motors.get(sc.motor.kind)
    kind.check(sc)
    validate_faults(sc.faults)
    for i, f in enumerate(sc.faults):
        if f.kind == "parameter_drift" and f.parameter not in kind.driftable:
            can = ", ".join(kind.driftable) or "none"
            raise ConfigError(f"faults[{i}] (parameter_drift): {f.parameter!r} is not a "
                              f"parameter of the {kind.name} motor (it can drift: {can})")
