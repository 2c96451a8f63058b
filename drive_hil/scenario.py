"""Scenario files: TOML with a strict schema, dotted ``--set`` overrides.

Every table and key is declared here as a frozen dataclass; an unknown key, a wrong type or
an out-of-range value is a :class:`ConfigError` naming the key. ``--set a.b=VALUE`` takes a
TOML value (``--set run.duration_s=0.5``, ``--set load.kind="step"``); a bare word that is
not valid TOML is taken as a string (``--set load.kind=step``).
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from controller.laws.pmsm_mras import MrasGains, ObserverGains
from drive_hil.errors import ConfigError
from emulator.plant.pmsm import PmsmParams
from emulator.plant.srm import SrmParams

__all__ = ["Scenario", "apply_overrides", "load_scenario"]


def _choice(*values: str) -> dict[str, Any]:
    return {"choices": values}


def _pos() -> dict[str, Any]:
    return {"min": 0.0, "exclusive": True}


def _nonneg() -> dict[str, Any]:
    return {"min": 0.0}


WIRE_FAULTS = ("drop", "delay", "duplicate", "reorder", "corrupt", "wrong_counter", "wrong_crc",
               "burst_loss", "silence")
PLANT_FAULTS = ("stuck_encoder", "encoder_noise", "encoder_offset", "current_sensor_gain",
                "current_sensor_offset", "open_phase", "parameter_drift")


@dataclass(frozen=True)
class FaultConfig:
    """One ``[[faults]]`` table: what, where, when, how much."""

    kind: str = field(default="drop", metadata=_choice(*WIRE_FAULTS, *PLANT_FAULTS))
    #: a message name, ``sensor`` / ``command`` (a whole direction) for wire faults; the
    #: sensor (``encoder``, ``currents``) or ``plant`` for plant faults
    target: str = "sensor"
    start_s: float = field(default=0.0, metadata=_nonneg())
    end_s: float = math.inf
    #: drop: per frame; corrupt, duplicate, reorder, wrong_counter, wrong_crc, delay: per frame
    probability: float = field(default=1.0, metadata={"min": 0.0, "max": 1.0})
    #: delay: how long a frame is held (wall time)
    delay_s: float = field(default=0.0, metadata=_nonneg())
    #: burst_loss: frames lost in one burst (below 15, the E2E counter's range)
    count: int = field(default=1, metadata={"min": 1, "max": 13})
    #: burst_loss: one burst every interval_s from start_s
    interval_s: float = field(default=math.inf, metadata=_pos())
    #: corrupt: XOR mask applied to payload byte ``byte``
    mask: int = field(default=0x10, metadata={"min": 1, "max": 255})
    byte: int = field(default=3, metadata={"min": 1, "max": 7})
    #: plant faults: offset [rad or A], gain factor, noise std [rad], drift rate [1/s]
    value: float = 0.0
    #: current_sensor_* and open_phase: phase a, b, c (or all)
    phase: str = field(default="a", metadata=_choice("a", "b", "c", "all"))
    #: parameter_drift: which parameter drifts (relative rate ``value`` per second)
    parameter: str = field(default="r_s", metadata=_choice("r_s", "psi_m"))


@dataclass(frozen=True)
class TimingConfig:
    """CANoe-style cycle-time checks (real-time mode), driven by each message's cycle."""

    #: relative bound: an interval outside (1 +- rel_tolerance) x cycle is a violation
    rel_tolerance: float = field(default=0.5, metadata={"min": 0.0, "max": 10.0})
    #: absolute bounds on the interval [s] (absent: not checked)
    abs_min_s: float | None = None
    abs_max_s: float | None = None
    #: no new data for this many cycles is a timeout
    timeout_cycles: int = field(default=3, metadata={"min": 1})


@dataclass(frozen=True)
class RunConfig:
    mode: str = field(default="lockstep", metadata=_choice("lockstep", "realtime"))
    control_period_s: float = field(default=1e-4, metadata=_pos())
    duration_s: float = field(default=0.5, metadata=_pos())
    axis: int = field(default=0, metadata={"min": 0, "max": 7})
    #: lockstep: longest wait for the command answering one sample
    command_timeout_s: float = field(default=0.2, metadata=_pos())
    #: consecutive periods without a valid command before the latched safe state
    watchdog_periods: int = field(default=20, metadata={"min": 1, "max": 2000})
    #: longest wait for the first command (the controller may start after the emulator)
    startup_timeout_s: float = field(default=15.0, metadata=_pos())
    #: controller: longest silence of the emulator before it gives up
    peer_timeout_s: float = field(default=3.0, metadata=_pos())
    status_period_s: float = field(default=0.01, metadata=_pos())
    #: real time: busy-wait this long before each tick for a precise start (costs CPU)
    spin_us: float = field(default=0.0, metadata={"min": 0.0, "max": 10000.0})
    log_file: str = "frames.blf"
    seed: int = 1
    #: each node asks the bus for its own axis's frames only (python-can ``set_filters``).
    #: On socketcan the kernel applies them: other axes' and unknown frames never reach
    #: Python, so per-axis cost stays flat, and they are not counted. Elsewhere python-can
    #: filters after receiving (same counts, no saving).
    receive_filters: bool = False


@dataclass(frozen=True)
class PmsmTable:
    r_s: float = PmsmParams.r_s
    l_d: float = PmsmParams.l_d
    l_q: float = PmsmParams.l_q
    psi_m: float = PmsmParams.psi_m
    n_p: int = PmsmParams.n_p
    j: float = PmsmParams.j
    b: float = PmsmParams.b

    def params(self) -> PmsmParams:
        try:
            return PmsmParams(**dataclasses.asdict(self))
        except ValueError as exc:
            raise ConfigError(f"motor.pmsm: {exc}") from exc


@dataclass(frozen=True)
class SrmTable:
    n_r: int = SrmParams.n_r
    r: float = SrmParams.r
    psi_s: float = SrmParams.psi_s
    a0: float = SrmParams.a0
    a1: float = SrmParams.a1
    a2: float = SrmParams.a2
    a3: float = SrmParams.a3
    j: float = SrmParams.j
    b: float = SrmParams.b
    #: a2 = a3 = 0: the plant is exactly the controller's model (convergence tests)
    matched: bool = False

    def params(self) -> SrmParams:
        d = dataclasses.asdict(self)
        matched = d.pop("matched")
        try:
            p = SrmParams(**d)
        except ValueError as exc:
            raise ConfigError(f"motor.srm: {exc}") from exc
        return p.matched if matched else p


@dataclass(frozen=True)
class MotorConfig:
    kind: str = field(default="pmsm", metadata=_choice("pmsm", "srm"))
    pmsm: PmsmTable = field(default_factory=PmsmTable)
    srm: SrmTable = field(default_factory=SrmTable)


@dataclass(frozen=True)
class PlantConfig:
    substeps: int = field(default=2, metadata={"min": 1, "max": 1000})
    v_dc: float = field(default=300.0, metadata=_pos())
    initial_speed_rpm: float = 0.0
    #: the drive's own protection: trip to the safe state above these
    max_current_a: float = field(default=30.0, metadata=_pos())
    max_speed_rpm: float = field(default=6000.0, metadata=_pos())


@dataclass(frozen=True)
class LoadConfig:
    kind: str = field(default="none", metadata=_choice("none", "constant", "step", "random"))
    #: constant and step: the torque [N m]; step: applied from start_s on
    torque_nm: float = 0.0
    start_s: float = field(default=0.0, metadata=_nonneg())
    #: the load ends here (inf: never)
    end_s: float = math.inf
    #: random: uniform in mean_nm +- bound_nm, a new value every hold_s
    mean_nm: float = 0.0
    bound_nm: float = field(default=0.0, metadata=_nonneg())
    hold_s: float = field(default=0.01, metadata=_pos())


@dataclass(frozen=True)
class ReferenceConfig:
    kind: str = field(default="step", metadata=_choice("step", "ramp", "trapezoid"))
    speed_rpm: float = 600.0
    start_s: float = field(default=0.0, metadata=_nonneg())
    #: ramp and trapezoid: time from 0 to speed_rpm
    ramp_s: float = field(default=0.05, metadata=_pos())
    #: trapezoid: time at speed_rpm before ramping back down to 0
    hold_s: float = field(default=0.1, metadata=_nonneg())
    i_d_a: float = 0.0


@dataclass(frozen=True)
class EstimateConfig:
    """Seed 001's estimators; each can be switched off on its own."""

    load: bool = False  # MRAS load torque (eqs. 13-15)
    flux: bool = False  # psi_m from the current observer (eq. 20)
    resistance: bool = False  # r_s from the current observer (eq. 21)
    #: initial estimates (absent: the controller model's values; T_L: 0)
    r_s0: float | None = None
    psi_m0: float | None = None
    t_load0: float = 0.0
    #: MRAS PI gains on v' b (eq. 15); defaults and their reasoning: MrasGains
    k_tp: float = field(default=MrasGains.k_tp, metadata=_nonneg())
    k_ti: float = field(default=MrasGains.k_ti, metadata=_nonneg())
    #: current observer pole shift and the PI gains of eqs. 20-21: ObserverGains
    g: float = field(default=ObserverGains.g, metadata=_nonneg())
    k_fp: float = field(default=ObserverGains.k_fp, metadata=_nonneg())
    k_fi: float = field(default=ObserverGains.k_fi, metadata=_nonneg())
    k_rp: float = field(default=ObserverGains.k_rp, metadata=_nonneg())
    k_ri: float = field(default=ObserverGains.k_ri, metadata=_nonneg())
    publish_period_s: float = field(default=1e-3, metadata=_pos())


@dataclass(frozen=True)
class ControllerConfig:
    law: str = field(default="iol", metadata=_choice("iol"))
    #: outer linear law of seed 001 eq. 10: s^2 + k_w2 s + k_w1 (and k_id for i_d)
    k_w1: float = field(default=10000.0, metadata=_nonneg())
    k_w2: float = field(default=140.0, metadata=_nonneg())
    #: integral of the speed error (removes the load's steady error until T_L is estimated)
    k_w0: float = field(default=2.0e5, metadata=_nonneg())
    k_id: float = field(default=1000.0, metadata=_nonneg())
    #: integral of the i_d error (not in the paper; for periods well above 0.1 ms)
    k_id0: float = field(default=0.0, metadata=_nonneg())
    #: rotor advance used in the inverse Park transform, in control periods (absent: 0.5 in
    #: lockstep, where a command acts at once, 1.5 in real time, where it acts a period later)
    angle_advance_periods: float | None = None
    #: real time: the compute budget per sample (absent: half a control period)
    compute_budget_s: float | None = None
    #: after the emulator reports its safe state, ask it to reset after this long (absent:
    #: never; the safe state then lasts to the end of the run)
    reset_after_s: float | None = None
    #: SRM (seed 000): commutation, update law, current gain K_I [1/s], speed-law bandwidths
    #: lambda_p, lambda_w [rad/s] (eq. 8), current command limit, balanced overlap
    commutator: str = field(default="simple", metadata=_choice("simple", "balanced"))
    update_law: str = field(default="known", metadata=_choice(
        "known", "lyapunov", "gradient", "normalized_gradient", "least_squares", "ls_forgetting"))
    #: SRM adaptive laws: the adaptation gain (absent: the law's default) and how wrong the
    #: controller's model starts (0.2: r, J, B 20 % high, c0 20 % low, c1 10 % low)
    adapt_gain: float | None = field(default=None, metadata=_nonneg())
    model_error: float = field(default=0.0, metadata={"min": -0.5, "max": 0.5})
    #: SRM adaptive laws: gain on the integral of the speed error added to eq. 21 [1/s^3]
    #: (not in the seed: it removes the steady speed error that a model mismatch leaves
    #: under load; 0 is the law as printed). Below K_a K_w for stability.
    k_e0: float = field(default=0.0, metadata=_nonneg())
    #: SRM ls_forgetting: the forgetting factor lambda of eq. 34 [1/s]
    forgetting: float = field(default=0.5, metadata=_nonneg())
    k_i: float = field(default=2000.0, metadata=_pos())
    lambda_p: float = field(default=40.0, metadata=_pos())
    lambda_w: float = field(default=40.0, metadata=_pos())
    i_max: float = field(default=50.0, metadata=_pos())
    overlap_deg: float = field(default=60.0, metadata={"min": 1.0, "max": 60.0})
    #: the controller's model of the motor (defaults: the plant's own values)
    model: PmsmTable | None = None
    estimate: EstimateConfig = field(default_factory=EstimateConfig)


@dataclass(frozen=True)
class CriteriaConfig:
    speed_final_error_rpm: float = field(default=1.0, metadata=_pos())
    i_d_final_error_a: float = field(default=0.05, metadata=_pos())
    speed_rms_error_rpm: float = field(default=math.inf, metadata=_pos())
    lost_frames: int = field(default=0, metadata={"min": 0})
    #: real time: deadline misses (commands late or missing) per cycle at most
    miss_rate: float = field(default=math.inf, metadata=_nonneg())
    #: a run that enters the safe state (and, in real time, leaves it) may still pass
    safe_state_allowed: bool = False
    #: every enabled estimate ends within this relative error of the truth
    estimate_rel_error: float = field(default=math.inf, metadata=_pos())
    #: the final errors are averaged over this last part of the run
    final_window_s: float = field(default=0.02, metadata=_pos())
    #: SRM: torque ripple at most (definition: drive_hil/report.py torque_ripple) and its window
    torque_ripple: float = field(default=math.inf, metadata=_pos())
    ripple_window_s: float = field(default=0.02, metadata=_pos())


@dataclass(frozen=True)
class Scenario:
    name: str = "scenario"
    description: str = ""
    run: RunConfig = field(default_factory=RunConfig)
    motor: MotorConfig = field(default_factory=MotorConfig)
    plant: PlantConfig = field(default_factory=PlantConfig)
    load: LoadConfig = field(default_factory=LoadConfig)
    reference: ReferenceConfig = field(default_factory=ReferenceConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    criteria: CriteriaConfig = field(default_factory=CriteriaConfig)
    timing: TimingConfig = field(default_factory=TimingConfig)
    faults: tuple[FaultConfig, ...] = ()
    source: str = field(default="", metadata={"internal": True})

    @property
    def cycles(self) -> int:
        return max(1, round(self.run.duration_s / self.run.control_period_s))

    def plant_params(self) -> PmsmParams:
        return self.motor.pmsm.params()

    def srm_params(self) -> SrmParams:
        return self.motor.srm.params()

    def controller_model(self) -> PmsmParams:
        return (self.controller.model or self.motor.pmsm).params()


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
    if typ is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{path}: expected a number, got {value!r}")
        return float(value)
    if typ is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{path}: expected an integer, got {value!r}")
        return value
    if typ is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{path}: expected true or false, got {value!r}")
        return value
    if typ is str:
        if not isinstance(value, str):
            raise ConfigError(f"{path}: expected a string, got {value!r}")
        return value
    raise ConfigError(f"{path}: unsupported type {_type_name(typ)}")  # pragma: no cover


def _check(value: Any, meta: Any, path: str) -> None:
    if "choices" in meta and value not in meta["choices"]:
        raise ConfigError(f"{path}: {value!r} is not one of {', '.join(meta['choices'])}")
    if isinstance(value, int | float) and not isinstance(value, bool):
        if isinstance(value, float) and math.isnan(value):
            raise ConfigError(f"{path}: NaN is not a value")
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
            f"unknown key {', '.join(unknown)} in {where}; known: {', '.join(sorted(fields))}"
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


def load_scenario(path: str | Path, overrides: list[str] | None = None) -> Scenario:
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise ConfigError(f"cannot read scenario {p}: {exc.strerror or exc}") from exc
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"scenario {p} is not valid TOML: {exc}") from exc
    data.setdefault("name", p.stem)
    apply_overrides(data, overrides or [])
    sc = _build(Scenario, data, "")
    _cross_check(sc)
    return dataclasses.replace(sc, source=str(p))


def _cross_check(sc: Scenario) -> None:
    r = sc.run
    if r.watchdog_periods * 2 >= 4096:
        raise ConfigError("run.watchdog_periods must stay below 2048 (12-bit sequence numbers)")
    if r.status_period_s < r.control_period_s:
        raise ConfigError("run.status_period_s must be at least run.control_period_s")
    if sc.cycles > 50_000_000:
        raise ConfigError("run.duration_s / run.control_period_s exceeds 50 million cycles")
    suffix = Path(r.log_file).suffix.lower()
    if suffix not in (".blf", ".asc", ".log", ".mf4", ".csv", ".trc"):
        raise ConfigError(f"run.log_file: unsupported log format {suffix!r} (blf, asc, log, mf4)")
    c = sc.controller
    k_a, k_w = c.lambda_p + c.lambda_w, c.lambda_p * c.lambda_w
    if c.k_e0 >= k_a * k_w:
        # s^3 + K_a s^2 + K_w s + K_e0 is stable only for K_e0 < K_a K_w (Routh)
        raise ConfigError(f"controller.k_e0 = {c.k_e0:g} makes the SRM speed loop unstable: "
                          f"it must stay below (lambda_p + lambda_w) lambda_p lambda_w = "
                          f"{k_a * k_w:g}")
    sc.plant_params()
    sc.controller_model()
    sc.srm_params()
    from drive_hil.faults import validate_faults

    validate_faults(sc)
