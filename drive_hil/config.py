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
    "LoadConfig",
    "MotorConfig",
    "PlantConfig",
    "ReferenceConfig",
    "RunConfig",
    "Scenario",
    "TimingConfig",
]


def _choice(*values: str) -> dict[str, Any]:
    return {"choices": values}


def _pos() -> dict[str, Any]:
    return {"min": 0.0, "exclusive": True}


def _nonneg() -> dict[str, Any]:
    return {"min": 0.0}


def _limit(**meta: Any) -> dict[str, Any]:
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
    mode: str = field(default="lockstep", metadata=_choice("lockstep", "realtime"))
    control_period_s: float = field(default=1e-4, metadata=_pos())
    duration_s: float = field(default=0.5, metadata=_pos())
    axis: int = field(default=0, metadata={"min": 0, "max": 7})
    #: lockstep: a sample whose answer has not come this long after it was offered is offered
    #: again (a slow or stopped controller only costs wall time; see peer_timeout_s)
    command_timeout_s: float = field(default=0.02, metadata=_pos() | {"max": 60.0})
    #: consecutive periods without a valid command before the latched safe state
    watchdog_periods: int = field(default=20, metadata={"min": 1, "max": 2000})
    #: longest wait for the first command (the controller may start after the emulator)
    startup_timeout_s: float = field(default=15.0, metadata=_pos() | {"max": 86400.0})
    #: longest total silence of the peer before a node gives up (the controller ends; the
    #: emulator in lockstep latches PEER_LOST)
    peer_timeout_s: float = field(default=3.0, metadata=_pos() | {"max": 86400.0})
    status_period_s: float = field(default=0.01, metadata=_pos())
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
    frame_format: str = field(default="classic", metadata=_choice("classic", "fd"))
    #: the bus's nominal bit rate and (FD) data-phase bit rate [bit/s]: for the analysis
    #: (drive-hil wcrt --scenario, docs/timing.md); a real adapter is configured with its own
    bitrate: float = field(default=1_000_000.0, metadata=_pos() | {"max": 1_000_000.0})
    data_bitrate: float = field(default=5_000_000.0, metadata=_pos() | {"max": 16_000_000.0})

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
    params: Any = None


@dataclass(frozen=True)
class PlantConfig:
    substeps: int = field(default=2, metadata={"min": 1, "max": 1000})
    v_dc: float = field(default=300.0, metadata=_pos())
    initial_speed_rpm: float = 0.0
    #: the drive's own protection: trip to the safe state above these
    max_current_a: float = field(default=30.0, metadata=_pos())
    #: the over-speed trip; at most what RotorSpeed carries (327.67 rad/s: 3129 rpm)
    max_speed_rpm: float = field(default=3000.0, metadata=_pos())


@dataclass(frozen=True)
class LoadConfig:
    kind: str = field(default="none", metadata=_choice("none", "constant", "step", "random"))
    #: constant and step: the torque [N m]; step: applied from start_s on
    torque_nm: float = 0.0
    start_s: float = field(default=0.0, metadata=_nonneg())
    #: the load ends here (inf: never)
    end_s: float = field(default=math.inf, metadata={"min": 0.0, "unbounded": True})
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
    #: MRAS PI gains on v' b (eq. 15); absent: the defaults of
    #: drive_hil.controller.laws.pmsm_mras.MrasGains, with their reasoning
    k_tp: float | None = field(default=None, metadata=_nonneg())
    k_ti: float | None = field(default=None, metadata=_nonneg())
    #: current observer pole shift and the PI gains of eqs. 20-21; absent: ObserverGains'
    g: float | None = field(default=None, metadata=_nonneg())
    k_fp: float | None = field(default=None, metadata=_nonneg())
    k_fi: float | None = field(default=None, metadata=_nonneg())
    k_rp: float | None = field(default=None, metadata=_nonneg())
    k_ri: float | None = field(default=None, metadata=_nonneg())
    publish_period_s: float = field(default=1e-3, metadata=_pos())


@dataclass(frozen=True)
class ControllerConfig:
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
    #: the controller's model of the motor, a ``[controller.model]`` table of the motor
    #: kind's parameters (absent: the plant's own values)
    model: Any = None
    estimate: EstimateConfig = field(default_factory=EstimateConfig)


@dataclass(frozen=True)
class CriteriaConfig:
    speed_final_error_rpm: float = field(default=1.0, metadata=_limit(exclusive=True))
    i_d_final_error_a: float = field(default=0.05, metadata=_limit(exclusive=True))
    speed_rms_error_rpm: float = field(default=math.inf, metadata=_limit(exclusive=True))
    lost_frames: int = field(default=0, metadata={"min": 0})
    #: real time: deadline misses (commands late or missing) per cycle at most
    miss_rate: float = field(default=math.inf, metadata=_limit())
    #: a run that enters the safe state (and, in real time, leaves it) may still pass
    safe_state_allowed: bool = False
    #: every enabled estimate ends within this relative error of the truth
    estimate_rel_error: float = field(default=math.inf, metadata=_limit(exclusive=True))
    #: the final errors are averaged over this last part of the run
    final_window_s: float = field(default=0.02, metadata=_pos())
    #: SRM: torque ripple at most (definition: drive_hil/report.py torque_ripple) and its window
    torque_ripple: float = field(default=math.inf, metadata=_limit(exclusive=True))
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
