"""The settings both nodes read: the schema of a scenario as frozen dataclasses.

Loading, validation and ``--set`` overrides are orchestration (:mod:`drive_hil.scenario`);
this module only declares the tables, their defaults and the per-field limits
(``metadata``: ``choices``, ``min``, ``max``, ``exclusive``, ``unbounded``) that the loader
checks. Numbers must be finite unless the field is ``unbounded`` (inf: no limit).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from drive_hil.faults import FaultConfig

__all__ = [
    "ControllerConfig",
    "CriteriaConfig",
    "EstimateConfig",
    "InverterConfig",
    "LoadConfig",
    "MotorConfig",
    "PlantConfig",
    "ReferenceConfig",
    "RunConfig",
    "Scenario",
    "TimingConfig",
]


def choice(*values: str) -> dict[str, Any]:
    return {"choices": values}


def positive() -> dict[str, Any]:
    return {"min": 0.0, "exclusive": True}


def nonneg() -> dict[str, Any]:
    return {"min": 0.0}


def limit(**meta: Any) -> dict[str, Any]:
    """A pass limit: inf (the default where given) means no criterion."""
    return {"min": 0.0, "unbounded": True, **meta}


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


#: run.busy_poll_us's default in lockstep (docs/performance.md: RTF 1.5 -> 2.1 at 0.1 ms)
LOCKSTEP_BUSY_POLL_S = 50e-6


@dataclass(frozen=True)
class RunConfig:
    mode: str = field(default="lockstep", metadata=choice("lockstep", "realtime"))
    control_period_s: float = field(default=1e-4, metadata=positive())
    duration_s: float = field(default=0.5, metadata=positive())
    axis: int = field(default=0, metadata={"min": 0, "max": 7})
    #: lockstep: a sample whose answer has not come this long after it was offered is offered
    #: again (a slow or stopped controller only costs wall time; see peer_timeout_s)
    command_timeout_s: float = field(default=0.02, metadata=positive() | {"max": 60.0})
    #: consecutive periods without a valid command before the latched safe state
    watchdog_periods: int = field(default=20, metadata={"min": 1, "max": 2000})
    #: longest wait for the first command (the controller may start after the emulator);
    #: under drive-hil run it counts from when both nodes are ready (its start gate)
    startup_timeout_s: float = field(default=15.0, metadata=positive() | {"max": 86400.0})
    #: longest total silence of the peer before a node gives up (the controller ends; the
    #: emulator in lockstep latches PEER_LOST)
    peer_timeout_s: float = field(default=3.0, metadata=positive() | {"max": 86400.0})
    status_period_s: float = field(default=0.01, metadata=positive())
    #: real time: the share of control periods the rig may fail to serve on time (a tick
    #: that wakes more than a period late is an overrun, each period it could not serve
    #: counted) before the run ends as ``rig_overrun`` (exit 3): the host, not the controller
    max_overrun_rate: float = field(default=0.001, metadata={"min": 0.0, "max": 1.0})
    #: real time: the emulator's tick loop runs at this SCHED_FIFO priority where the host
    #: permits it (root, CAP_SYS_NICE or an rtprio limit), else on the normal scheduler; the
    #: report's ``sched`` says which. None: always the normal scheduler
    rig_priority: int | None = field(default=10, metadata={"min": 1, "max": 99})
    #: real time: seconds of the host's timer floor measured at the run's rate before it
    #: starts (drive-hil doctor's measurement), reported beside the run's own late rate
    floor_s: float = field(default=0.5, metadata={"min": 0.0, "max": 60.0})
    #: real time: busy-wait this long before each tick for a precise start (costs CPU)
    spin_us: float = field(default=0.0, metadata={"min": 0.0, "max": 10000.0})
    log_file: str = "frames.blf"
    seed: int = field(default=1, metadata={"min": 0})
    #: each node asks the bus for its own axis's frames only (python-can ``set_filters``).
    #: On socketcan the kernel applies them: other axes' and unknown frames never reach
    #: Python, so per-axis cost stays flat, and they are not counted. Elsewhere python-can
    #: filters after receiving (same counts, no saving).
    receive_filters: bool = False
    #: real time on the host (docs/timing.md): SCHED_FIFO priority of both node processes
    #: (1..99; absent: the normal scheduler), a CPU for each, memory locked (mlockall).
    #: Where the host does not permit one, the node stops with a clear error.
    realtime_priority: int | None = field(default=None, metadata={"min": 1, "max": 99})
    emulator_cpu: int | None = field(default=None, metadata={"min": 0})
    controller_cpu: int | None = field(default=None, metadata={"min": 0})
    lock_memory: bool = False
    #: drive-hil's lean links spin this long on a non-blocking receive before they sleep in
    #: the kernel: a lockstep round trip then pays no wake-up latency (measured in
    #: docs/performance.md). It costs CPU while the peer computes; 0 always sleeps.
    #: None (the default): 50 us in lockstep, where each node only waits for the other, and
    #: 0 in real time, where it would spin through most of every period
    busy_poll_us: float | None = field(default=None, metadata={"min": 0.0, "max": 100000.0})
    #: the wire contract: "classic" (dbc/drive.dbc, 8-byte frames) or "fd" (dbc/drive_fd.dbc:
    #: one CAN FD SensorSample per sample and an FD command, bit rate switching on)
    frame_format: str = field(default="classic", metadata=choice("classic", "fd"))
    #: the bus's nominal bit rate and (FD) data-phase bit rate [bit/s]: for the analysis
    #: (drive-hil wcrt --scenario, docs/timing.md); a real adapter is configured with its own
    bitrate: float = field(default=1_000_000.0, metadata=positive() | {"max": 1_000_000.0})
    data_bitrate: float = field(default=5_000_000.0, metadata=positive() | {"max": 16_000_000.0})

    def busy_poll_s(self) -> float:
        """``busy_poll_us`` in seconds, its default resolved by the mode."""
        if self.busy_poll_us is not None:
            return self.busy_poll_us * 1e-6
        return LOCKSTEP_BUSY_POLL_S if self.mode == "lockstep" else 0.0


@dataclass(frozen=True)
class MotorConfig:
    """``[motor]``: the kind (a name in the motor registry, :mod:`drive_hil.motors`) and its
    parameters, resolved from the ``[motor.<kind>]`` table (a frozen parameter dataclass of
    :mod:`drive_hil.models`)."""

    kind: str = "pmsm"
    #: the kind's parameters, from its ``[motor.<kind>]`` table (not a key of its own)
    params: Any = field(default=None, metadata={"internal": True})


@dataclass(frozen=True)
class PlantConfig:
    substeps: int = field(default=2, metadata={"min": 1, "max": 1000})
    v_dc: float = field(default=300.0, metadata=positive())
    initial_speed_rpm: float = 0.0
    #: the drive's own protection: trip to the safe state above these
    max_current_a: float = field(default=30.0, metadata=positive())
    #: the over-speed trip; at most what RotorSpeed carries (327.67 rad/s: 3129 rpm)
    max_speed_rpm: float = field(default=3000.0, metadata=positive())
    #: outputs off (OutputEnable = 0, the safe state): "open", every switch off as
    #: dbc/drive.dbc says (PMSM: the freewheeling diodes, which rectify into the DC link
    #: above its voltage; SRM: -v_dc through the diodes until each current is zero), or
    #: "short" (PMSM: the active short circuit of the three lower switches; SRM: the
    #: zero-voltage freewheeling loop)
    safe_state: str = field(default="open", metadata=choice("open", "short"))


@dataclass(frozen=True)
class InverterConfig:
    """``[inverter]``: the bridge's switching, averaged over the PWM period (all zero: the
    ideal bridge). A phase's error voltage depends on the sign of its current
    (:func:`drive_hil.emulator.inverter.leg_error`)."""

    #: the blanking time between a leg's two switches [s] (the two-level bridge; the SRM's
    #: asymmetric half bridges need none, and refuse it)
    dead_time_s: float = field(default=0.0, metadata=nonneg())
    #: the PWM carrier [Hz]: dead time costs dead_time_s x pwm_hz x v_dc per phase
    pwm_hz: float = field(default=10000.0, metadata=positive())
    #: forward drops of a conducting switch and diode [V]
    v_switch_drop: float = field(default=0.0, metadata=nonneg())
    v_diode_drop: float = field(default=0.0, metadata=nonneg())

    @property
    def ideal(self) -> bool:
        return self.dead_time_s == 0 and self.v_switch_drop == 0 and self.v_diode_drop == 0


@dataclass(frozen=True)
class LoadConfig:
    """``[load]``: an active torque of time (none, constant, step, random: it can drive a
    stopped rotor backwards) or a passive load of the speed (friction: Coulomb plus viscous;
    fan: k omega^2 against the rotation), which only resists
    (:mod:`drive_hil.emulator.plant.mechanics`)."""

    kind: str = field(default="none", metadata=choice("none", "constant", "step", "random",
                                                      "friction", "fan"))
    #: constant and step: the torque [N m]; step: applied from start_s on
    torque_nm: float = 0.0
    start_s: float = field(default=0.0, metadata=nonneg())
    #: the load ends here (inf: never)
    end_s: float = field(default=math.inf, metadata={"min": 0.0, "unbounded": True})
    #: random: uniform in mean_nm +- bound_nm, a new value every hold_s
    mean_nm: float = 0.0
    bound_nm: float = field(default=0.0, metadata=nonneg())
    hold_s: float = field(default=0.01, metadata=positive())
    #: friction: the Coulomb level T_c [N m] and the viscous coefficient B_v [N m s/rad]
    coulomb_nm: float = field(default=0.0, metadata=nonneg())
    viscous_nms: float = field(default=0.0, metadata=nonneg())
    #: fan: T = fan_k omega^2 against the rotation [N m s^2/rad^2]
    fan_k: float = field(default=0.0, metadata=nonneg())

    @property
    def passive(self) -> bool:
        return self.kind in ("friction", "fan")


@dataclass(frozen=True)
class ReferenceConfig:
    kind: str = field(default="step", metadata=choice("step", "ramp", "trapezoid"))
    speed_rpm: float = 600.0
    start_s: float = field(default=0.0, metadata=nonneg())
    #: ramp and trapezoid: time from 0 to speed_rpm
    ramp_s: float = field(default=0.05, metadata=positive())
    #: trapezoid: time at speed_rpm before ramping back down to 0
    hold_s: float = field(default=0.1, metadata=nonneg())
    i_d_a: float = 0.0


@dataclass(frozen=True)
class EstimateConfig:
    """``[controller.estimate]``: what every estimating controller shares. A motor kind's own
    estimator keys (the PMSM's ``load``, ``flux``, ...) go to its controller table."""

    #: how often the controller publishes its estimates (ControllerEstimates)
    publish_period_s: float = field(default=1e-3, metadata=positive())


@dataclass(frozen=True)
class ControllerConfig:
    """``[controller]``: what every controller has. The keys of the motor kind's own table
    (its gains, laws, estimators: ``MotorKind.controller_table``) sit in the same TOML table
    and land in ``settings``."""

    #: rotor advance used in the inverse Park transform, in control periods (absent: 0.5 in
    #: lockstep, where a command acts at once, 1.5 in real time, where it acts a period later)
    angle_advance_periods: float | None = None
    #: real time: the compute budget per sample (absent: half a control period)
    compute_budget_s: float | None = None
    #: after the emulator reports its safe state, ask it to reset after this long (absent:
    #: never; the safe state then lasts to the end of the run)
    reset_after_s: float | None = None
    estimate: EstimateConfig = field(default_factory=EstimateConfig)
    #: the controller's model of the motor, a ``[controller.model]`` table of the motor
    #: kind's parameters (absent: the plant's own values)
    model: Any = field(default=None, metadata={"internal": True})
    #: the motor kind's own controller settings (an instance of its controller_table)
    settings: Any = field(default=None, metadata={"internal": True})


@dataclass(frozen=True)
class CriteriaConfig:
    """``[criteria]``: the pass criteria of every run. A motor kind's own criteria keys
    (``MotorKind.criteria_table``) sit in the same TOML table and land in ``settings``."""

    speed_final_error_rpm: float = field(default=1.0, metadata=limit(exclusive=True))
    speed_rms_error_rpm: float = field(default=math.inf, metadata=limit(exclusive=True))
    lost_frames: int = field(default=0, metadata={"min": 0})
    #: real time: deadline misses (commands late or missing) per cycle at most
    miss_rate: float = field(default=math.inf, metadata=limit())
    #: a run that enters the safe state (and, in real time, leaves it) may still pass
    safe_state_allowed: bool = False
    #: every enabled estimate ends within this relative error of the truth
    estimate_rel_error: float = field(default=math.inf, metadata=limit(exclusive=True))
    #: the final errors are averaged over this last part of the run
    final_window_s: float = field(default=0.02, metadata=positive())
    #: the motor kind's own criteria (an instance of its criteria_table)
    settings: Any = field(default=None, metadata={"internal": True})


@dataclass(frozen=True)
class Scenario:
    name: str = "scenario"
    description: str = ""
    run: RunConfig = field(default_factory=RunConfig)
    motor: MotorConfig = field(default_factory=MotorConfig)
    plant: PlantConfig = field(default_factory=PlantConfig)
    inverter: InverterConfig = field(default_factory=InverterConfig)
    load: LoadConfig = field(default_factory=LoadConfig)
    reference: ReferenceConfig = field(default_factory=ReferenceConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    criteria: CriteriaConfig = field(default_factory=CriteriaConfig)
    timing: TimingConfig = field(default_factory=TimingConfig)
    faults: tuple[FaultConfig, ...] = ()
    source: str = field(default="", metadata={"internal": True})
    #: the --set overrides applied to the file, in order
    overrides: tuple[str, ...] = field(default=(), metadata={"internal": True})

    @property
    def cycles(self) -> int:
        return max(1, round(self.run.duration_s / self.run.control_period_s))

    def plant_params(self) -> Any:
        """The motor's parameters (a frozen dataclass of :mod:`drive_hil.models`)."""
        return self.motor.params

    def controller_model(self) -> Any:
        """What a model-based controller knows of the motor."""
        return self.controller.model if self.controller.model is not None else self.motor.params
