"""What each node says about its run (emulator.json, controller.json): typed, so that every
reader is checked. A renamed key is a mypy error in the report, not a criterion that passes
silently on a default 0.

The nodes build these (``EmulatorResult.summary``, ``ControllerResult.summary``); the node
processes add where they ran; the report, the fault table and the runner read them.
"""

from __future__ import annotations

from typing import Any, NotRequired, TypedDict


class FrameCounts(TypedDict):
    tx: int
    rx: int


class CommandCounts(TypedDict):
    used: int
    lost: int
    late: int
    deadline_misses: int
    output_disabled: int
    voltage_saturated: int
    reoffers: int
    realtime_would_miss: int
    #: real time: samples not answered in time because the emulator published them late
    emulator_misses: NotRequired[int]


class SafeState(TypedDict):
    entered: bool
    at_s: float | None
    reason: str | None
    fault: str | None
    last_command_s: float | None
    latched_at_end: bool


class EmulatorSummary(TypedDict):
    exit_reason: str
    #: the record that could not be written (a full disk), when that ended the run
    record_error: str | None
    mode: str
    cycles: int
    sim_time_s: float
    wall_time_s: float
    loop_wall_time_s: float
    cpu_s: float
    frames: FrameCounts
    commands: CommandCounts
    rx_counters: dict[str, int]
    e2e: dict[str, dict[str, int]]
    latency_us: dict[str, float | None]
    latency_histogram: dict[str, list[float]]
    safe_state: SafeState
    events: list[dict[str, Any]]
    timing: dict[str, Any]
    faults_injected: dict[str, int]
    #: the published estimates' columns (kept apart in estimates.npz, not in emulator.json)
    estimates_series: NotRequired[dict[str, Any]]
    link: dict[str, int]
    sensor_saturation: dict[str, dict[str, float]]
    fault_reactions: dict[str, dict[str, int]]
    engine: dict[str, Any]
    # real time only
    tick_jitter_us: NotRequired[dict[str, float | None]]
    tick_misses: NotRequired[int]
    emulator_late_ticks: NotRequired[int]
    overrun: NotRequired[dict[str, Any]]
    floor: NotRequired[dict[str, Any]]
    # added by the emulator process (drive-hil emulator)
    log_file: NotRequired[str]
    pid: NotRequired[int]
    log_frames: NotRequired[int]
    host_realtime: NotRequired[dict[str, Any]]
    foreign_modules: NotRequired[list[str]]
    peak_rss_mib: NotRequired[float]


class ControllerSummary(TypedDict):
    exit_reason: str
    why: str | None
    emulator_period_s: float | None
    engine: dict[str, Any]
    samples: int
    frames: FrameCounts
    incomplete_samples: int
    safe_answers: int
    rx_rejected: dict[str, int]
    e2e: dict[str, dict[str, int]]
    compute_us: dict[str, float | None]
    compute_overruns: int
    estimates_sent: int
    resets_sent: int
    timing: dict[str, Any]
    faults_injected: dict[str, int]
    cpu_s: float
    nonfinite_outputs: int
    safe_outputs_on_silence: int
    estimator_resets: int
    answers_repeated: int
    link: dict[str, int]
    #: the emulator's last DriveState and FaultCode (DBC values), as the controller heard them
    emulator_state: int | None
    emulator_fault: int | None
    # added by the controller process (drive-hil controller)
    pid: NotRequired[int]
    host_realtime: NotRequired[dict[str, Any]]
    foreign_modules: NotRequired[list[str]]


__all__ = ["CommandCounts", "ControllerSummary", "EmulatorSummary", "FrameCounts",
           "SafeState"]
