"""The emulator node: a plant (any motor kind's adapter) behind CAN, in lockstep or in real time.

Lockstep: for each control period k the node publishes EncoderSample k and PhaseCurrents k,
waits (bounded, ``run.command_timeout_s``) for the VoltageCommand answering k, then integrates
one period with that command held. Simulated time never depends on host speed, so a run is
reproducible bit for bit on one platform. A command that does not come is counted as lost and
the previous one is held; after ``run.watchdog_periods`` consecutive losses the node latches
its safe state (zero voltage vector) and ends the run.

Real time: the node ticks on absolute deadlines (perf_counter_ns, ``due += period``, no
drift). At tick k it integrates the period k-1..k with the command it applied, publishes
sample k, and applies for k..k+1 the newest valid command received so far (zero-order hold):
normally the one answering k-1. The answer to sample j is due by tick j+1; one that comes
later is counted late and is used only while no newer one exists. No new command for
``run.watchdog_periods`` ticks latches the safe state, which lasts, the plant still running
at zero voltage and the status frame saying so, until a DriveRequest RESET_FAULT.

Both modes trip to the safe state on over-current and over-speed, like a drive's protection,
and record every frame sent and received (not the node's own echoes).
"""

from __future__ import annotations

import array
import contextlib
import ctypes
import gc
import signal
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from drive_hil.config import Scenario
from drive_hil.emulator.adapters import PlantAdapter
from drive_hil.emulator.load import LoadProfile
from drive_hil.errors import Interrupted, PlantError
from drive_hil.faults import FaultReactions, PlantFaults, WireFaults
from drive_hil.records import MemoryRecorder, RecordError, StreamRecorder
from drive_hil.summaries import EmulatorSummary, SafeState
from drive_hil.timing import (
    Clock,
    CycleMonitor,
    Durations,
    MonotonicClock,
    histogram_us,
    percentiles_us,
)
from drive_hil.units import RPM, TWO_PI
from drive_hil.wire.e2e import COUNTER_MODULO, E2EReceiver, E2EStatus, accept
from drive_hil.wire.frames import (
    FLAG_ERROR,
    FLAG_EXTENDED,
    FLAG_FD,
    FLAG_REMOTE,
    FOREIGN,
    Frame,
    FrameLink,
    SentFrames,
    as_link,
    returns_own_frames,
)
from drive_hil.wire.protocol import Protocol, value_enum

if TYPE_CHECKING:  # python-can only where a python-can bus is used: not in a node process
    import can


@dataclass
class RxCounters:
    """What the node received that it did not use, by reason."""

    unknown_id: int = 0
    other_axis: int = 0
    own_echo: int = 0
    #: frames with this emulator's own IDs that it did not send: another emulator on the axis
    foreign_sender: int = 0
    error_or_remote: int = 0
    wrong_length: int = 0
    wrong_crc: int = 0
    out_of_range: int = 0
    e2e_sequence: int = 0
    stale_command: int = 0
    future_command: int = 0
    #: further answers to sample 0, to the queued start-up offers that docs/protocol.md asks
    #: a controller to answer: counted apart, never a rejection
    startup_answers: int = 0

    @property
    def rejected(self) -> int:
        return (self.unknown_id + self.error_or_remote + self.wrong_length + self.wrong_crc
                + self.out_of_range + self.e2e_sequence + self.future_command)


@dataclass
class EmulatorResult:
    exit_reason: str
    mode: str
    cycles: int
    sim_time_s: float
    #: from run() to the end (a real-time run's floor and the start-up handshake included)
    wall_time_s: float
    #: the loop's own: from the first period to the end
    loop_wall_time_s: float
    tx: int
    rx: int
    commands_used: int
    commands_lost: int
    commands_late: int
    deadline_misses: int
    output_disabled_cycles: int
    voltage_saturated_cycles: int
    safe_state: SafeState
    rx_counters: RxCounters
    e2e: dict[str, dict[str, int]]
    latency_ns: Durations
    tick_lateness_ns: Durations
    #: the plant trace by column (in memory with a MemoryRecorder; empty when streamed)
    trace: dict[str, np.ndarray]
    timing: dict[str, Any] = field(default_factory=dict)
    faults_injected: dict[int, int] = field(default_factory=dict)
    estimates_series: dict[str, np.ndarray] = field(default_factory=dict)
    events: list[dict[str, Any]] = field(default_factory=list)
    cpu_s: float = 0.0
    frames: list[tuple[float, int, bytes, bool]] = field(repr=False, default_factory=list)
    tick_misses: int = 0
    link: dict[str, int] = field(default_factory=dict)
    interrupted_by: int | None = None
    reoffers: int = 0
    realtime_would_miss: int = 0
    #: samples not answered in time because the emulator itself published them late
    emulator_misses: int = 0
    #: signal -> [samples whose value the wire's range clipped, simulated time of the first]
    sensor_saturation: dict[str, list[float]] = field(default_factory=dict)
    #: fault index -> what the controller did about its injections (reaction -> count)
    fault_reactions: dict[int, dict[str, int]] = field(default_factory=dict)
    #: real time: the engine that ran, the rig's overruns, the host's floor before the run
    engine: dict[str, str] = field(default_factory=dict)
    overrun: dict[str, Any] = field(default_factory=dict)
    floor: dict[str, Any] = field(default_factory=dict)
    #: the record that could not be written (a full disk), when that ended the run
    record_error: str | None = None

    def summary(self) -> EmulatorSummary:
        out: EmulatorSummary = {
            "exit_reason": self.exit_reason,
            "record_error": self.record_error,
            "mode": self.mode,
            "cycles": self.cycles,
            "sim_time_s": round(self.sim_time_s, 9),
            "wall_time_s": round(self.wall_time_s, 6),
            "loop_wall_time_s": round(self.loop_wall_time_s, 6),
            "cpu_s": round(self.cpu_s, 6),
            "frames": {"tx": self.tx, "rx": self.rx},
            "commands": {
                "used": self.commands_used,
                "lost": self.commands_lost,
                "late": self.commands_late,
                "deadline_misses": self.deadline_misses,
                "output_disabled": self.output_disabled_cycles,
                "voltage_saturated": self.voltage_saturated_cycles,
                "reoffers": self.reoffers,
                "realtime_would_miss": self.realtime_would_miss,
            },
            "rx_counters": {**self.rx_counters.__dict__, "rejected": self.rx_counters.rejected},
            "e2e": self.e2e,
            "latency_us": percentiles_us(self.latency_ns),
            "latency_histogram": histogram_us(self.latency_ns),
            "safe_state": self.safe_state,
            "events": self.events,
            "timing": self.timing,
            "faults_injected": {str(k): v for k, v in self.faults_injected.items()},
            "estimates_series": self.estimates_series,
            "link": self.link,
            "sensor_saturation": {k: {"samples": int(n), "first_at_s": round(t0, 9)}
                                  for k, (n, t0) in self.sensor_saturation.items()},
            "fault_reactions": {str(k): v for k, v in self.fault_reactions.items()},
            "engine": self.engine,
        }
        if self.mode == "realtime":
            out["tick_jitter_us"] = {k: v for k, v in percentiles_us(self.tick_lateness_ns).items()
                                     if k != "count"}
            out["tick_misses"] = self.tick_misses
            # the emulator's own lateness (a tick that ran into the next period), apart from
            # the commands that came after their deadline (commands.late)
            out["emulator_late_ticks"] = self.tick_misses
            out["commands"]["emulator_misses"] = self.emulator_misses
            out["overrun"] = self.overrun
            out["floor"] = self.floor
        return out


def _set_timer_slack(ns: int) -> None:
    """Linux: let select()/nanosleep wake within ns instead of the default 50 us."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(29, ctypes.c_ulong(ns), 0, 0, 0)  # PR_SET_TIMERSLACK
    except (OSError, AttributeError):
        pass


class EmulatorNode:
    """Wraps the plant as a CAN node. Takes any :class:`can.BusABC` and a clock."""

    def __init__(self, scenario: Scenario, bus: can.BusABC | FrameLink, plant: PlantAdapter,
                 clock: Clock | None = None, progress: bool = False,
                 recorder: MemoryRecorder | StreamRecorder | None = None) -> None:
        self.sc = scenario
        fd = scenario.run.frame_format == "fd"
        self.link = as_link(bus, fd=fd)
        self.clock = clock or MonotonicClock()
        self.progress = progress
        self.proto = p = Protocol(scenario.run.axis, frame_format=scenario.run.frame_format)
        # frames this node never takes: FD ones too, unless the wire contract is FD
        self.foreign = FOREIGN & ~FLAG_FD if fd else FOREIGN
        self.S, self.F = p.drive_state, p.fault_code
        self.plant = plant
        self.load = LoadProfile(scenario.load, scenario.run.seed)
        self.dt = scenario.run.control_period_s
        #: lockstep records its frames on simulated time, real time on the wall clock
        self.lockstep = scenario.run.mode == "lockstep"
        self.period_ns = round(self.dt * 1e9)
        self.heard_ns = 0
        self.interrupted_by: int | None = None
        self.record_error: str | None = None
        self.substeps = scenario.plant.substeps
        self.v_dc = scenario.plant.v_dc
        self.i_max = scenario.plant.max_current_a
        self.w_max = scenario.plant.max_speed_rpm * RPM
        self.own_ids = {p.encoder.frame_id, p.currents.frame_id, p.status.frame_id,
                        p.timing.frame_id}
        # EmulatorTiming: the run's timing on the bus, from power-up
        self.timing_values = {"RunMode": int(p.run_mode[scenario.run.mode.upper()]),
                              "FrameFormat": int(p.frame_format_code[
                                  scenario.run.frame_format.upper()]),
                              "ControlPeriod": scenario.run.control_period_s,
                              "StatusPeriod": scenario.run.status_period_s}
        self.other_ids = p.all_axes_ids() - set(p.by_id)
        self.cmd_id = p.command.frame_id
        self.est_id = p.estimates.frame_id
        self.req_id = p.request.frame_id
        if scenario.run.receive_filters:  # as early as the node knows its IDs
            self.link.set_filters(p.emulator_rx_ids())
        # the command's signals by their DBC names
        ci = p.command.index
        self.i_answers, self.i_enable = ci["AnswersSeq"], ci["OutputEnable"]
        self.i_volts = (ci["Voltage_a"], ci["Voltage_b"], ci["Voltage_c"])
        self.output_on = int(p.output_enable.ON)
        encoder_status = value_enum(p.encoder.message, "EncoderStatus", ("OK", "SATURATED"))
        self.status_ok = int(encoder_status.OK)
        self.status_saturated = int(encoder_status.SATURATED)
        if p.fd:
            self.v_dc_wire = p.encoder.clamp("DcLinkVoltage", self.v_dc)
            self.sample_time_max = p.encoder.limits["SampleTime"][1]
        status = p.status
        self.sim_time_max = status.limits["SimTime"][1]
        self.missed_max = int(status.limits["MissedCommands"][1])
        self.rx_errors_max = int(status.limits["RxErrors"][1])
        self.e2e = {n: E2EReceiver(max_delta_counter=3)
                    for n in (p.COMMAND, p.ESTIMATES, p.REQUEST)}
        self.rx = RxCounters()
        self.sent_frames = SentFrames()
        #: own frames can come back through this link: told apart by what was sent
        self.echoes = returns_own_frames(self.link)
        self.rec = recorder if recorder is not None else MemoryRecorder(plant.trace_names)
        self.counters = dict.fromkeys(p.codecs, 0)
        self.tx = 0
        self.rx_total = 0
        self.state = self.S.INIT
        self.fault = self.F.NONE
        self.commands_lost = 0
        self.missed_on_wire = 0
        self.wall0 = self.clock.now_ns()  # run() sets it again at its start
        #: reject reason -> wall time after the start of its first occurrence (evidence)
        self.first_reject: dict[str, float] = {}
        # every estimate frame received: simulated time, set index, its values (flat doubles:
        # bounded memory for runs of any length)
        self._est_sets = list(plant.estimate_sets)
        self._est_width = max((len(v) for v in plant.estimate_sets.values()), default=0)
        self.estimates = array.array("d")
        self.sim_time = 0.0
        self.events: list[dict[str, Any]] = []
        self.reset_requested = False
        self.last_cmd_t = 0.0
        ids = {n: c.frame_id for n, c in p.codecs.items()}
        self.wire = WireFaults(scenario.faults, "sensor", scenario.run.seed, ids)
        # command-side faults the emulator applies as it receives (applied_by = "emulator")
        self.rx_wire = WireFaults(scenario.faults, "command", scenario.run.seed, ids,
                                  on_receive=True)
        if self.rx_wire.active:
            from drive_hil.emulator.rxfaults import FaultyReceiveLink

            self.link = FaultyReceiveLink(self.link, self.rx_wire, p.command.frame_id,
                                          p.command.length, p.COMMAND, lambda: self.sim_time,
                                          self.clock.wall_s, self._command_fault_injected)
        #: what the controller under test did about each injection
        self.reactions = FaultReactions()
        self._watched_sensor_log = 0
        self.plant_faults = PlantFaults(scenario.faults, scenario.run.seed)
        self.saturation: dict[str, list[float]] = {}
        tm = scenario.timing
        self.cmd_monitor = CycleMonitor(self.dt, tm.rel_tolerance, tm.abs_min_s, tm.abs_max_s,
                                        tm.timeout_cycles)
        #: real time: the engine that ran (drive_hil.emulator.engine), the rig's overruns and
        #: the host's timer floor measured before the run
        self.engine: Any = None
        self.overrun = {"events": 0, "periods": 0, "worst_ns": 0}
        self.floor: dict[str, Any] = {}
        self.sched = "other"
        self.latched_at_end: bool | None = None
        #: while the compiled engine runs: it sends EmulatorStatus (drive_hil.emulator.engine)
        self.status_sender: Any = None
        #: the process's check for a signal that came before the loop (drive_hil.signals)
        self.pending_signal: Any = None
        self.record_waits = 0
        self.final_state: tuple[float, ...] | None = None

    def overrun_rate(self, n_done: int) -> float:
        """The share of the run's periods the rig could not serve on time."""
        return self.overrun["periods"] / n_done if n_done else 0.0

    def progress_bar(self, total: int) -> Any:
        return _progress(total, self.progress)

    # ------------------------------------------------------------------ frames out
    def _send(self, name: str, **signals: float) -> None:
        codec = self.proto.codecs[name]
        n = self.counters[name]
        data = bytes(codec.pack(n, **signals))
        self.counters[name] = (n + 1) % COUNTER_MODULO
        if self.wire.active:
            for nm, d in self.wire.sent(name, data, self.sim_time, self.clock.wall_s()):
                self._emit(self.proto.codecs[nm].frame_id, d)
        else:
            self._emit(codec.frame_id, data)

    def _emit(self, fid: int, data: bytes) -> None:
        # stamped as it goes onto the bus (real time), or at its sample's simulated time
        self.rec.frame(self.sim_time if self.lockstep else self.clock.wall_s(), fid, data,
                       False)
        if self.echoes:
            self.sent_frames.add(fid, data)
        self.link.send(fid, data)
        self.tx += 1

    def _flush_delayed(self) -> None:
        for nm, d in self.wire.due(self.clock.wall_s()):
            self._emit(self.proto.codecs[nm].frame_id, d)

    def _send_sensors(self, seq: int, x: tuple[float, ...], t: float) -> None:
        p = self.proto
        res, modulo = p.angle_resolution, p.encoder_counts
        theta, omega = self.plant.angle_speed(x)
        i_a, i_b, i_c = self.plant.phase_currents(x)
        counts = int((theta % TWO_PI) / res) % modulo  # an encoder truncates to its last count
        if self.plant_faults.active:
            counts, currents = self.plant_faults.sensors(t, counts, res, modulo, (i_a, i_b, i_c))
            i_a, i_b, i_c = currents
        speed = p.encoder.clamp("RotorSpeed", omega)
        cur = p.currents
        currents = (cur.clamp("Current_a", i_a), cur.clamp("Current_b", i_b),
                    cur.clamp("Current_c", i_c))
        status = self.status_ok
        if speed != omega or currents != (i_a, i_b, i_c):  # the wire clips: never silently
            self._saturated("RotorSpeed" if speed != omega else "Current", t)
            if speed != omega and currents != (i_a, i_b, i_c):
                self._saturated("Current", t)
            status = self.status_saturated
        i_a, i_b, i_c = currents
        if p.fd:  # one FD frame: the encoder, the currents, the DC link and the sample time
            self._send(p.SENSOR, SampleSeq=seq, RotorAngle=counts * res, RotorSpeed=speed,
                       EncoderStatus=status, Current_a=i_a, Current_b=i_b, Current_c=i_c,
                       DcLinkVoltage=self.v_dc_wire,
                       SampleTime=min(t, self.sample_time_max))
        else:
            self._send(p.ENCODER, SampleSeq=seq, RotorAngle=counts * res, RotorSpeed=speed,
                       EncoderStatus=status)
            self._send(p.CURRENTS, SampleSeqLow=seq & p.seq_low_mask, Current_a=i_a,
                       Current_b=i_b, Current_c=i_c)
        if len(self.wire.log) > self._watched_sensor_log:  # a sensor fault hit this sample
            k = self._unwrap(seq)
            for i, _ in self.wire.log[self._watched_sensor_log:]:
                self.reactions.watch(k, i, "sensor")
            self._watched_sensor_log = len(self.wire.log)

    # ------------------------------------------------------------------ fault reactions
    def _unwrap(self, seq: int) -> int:
        """The sample number k of a sequence number, near the current cycle."""
        return self.cycle + self.proto.seq_delta(seq, self.cycle % self.proto.seq_modulo)

    def _command_fault_injected(self, fault: int, data: bytes) -> None:
        """A command-side fault hit the command ``data`` (as it was sent): watch its sample."""
        try:
            seq = int(self.proto.command.unpack(data)[self.i_answers])
        except Exception:  # not even a decodable command: nothing to watch
            return
        self.reactions.watch(self._unwrap(seq), fault, "command")

    def _answered(self, values: tuple[float, ...]) -> None:
        """A valid command: if it answers a sample a fault hit, note what the controller did
        (drive_hil.faults.FaultReactions)."""
        if self.reactions.watching:
            self.reactions.answered(self._unwrap(int(values[self.i_answers])),
                                    int(values[self.i_enable]) == self.output_on)

    def _saturated(self, signal: str, t: float) -> None:
        entry = self.saturation.get(signal)
        if entry is None:
            self.saturation[signal] = [1, t]
        else:
            entry[0] += 1

    def _send_status(self, sim_time: float) -> None:
        if self.status_sender is not None:  # the compiled engine sends it, with its counters
            self.status_sender(sim_time)
            return
        # the DBC's counters saturate and never count down (the final tally of lost
        # commands is recomputed at the end of a real-time run, and may be lower)
        self.missed_on_wire = max(self.missed_on_wire, min(self.commands_lost, self.missed_max))
        self._send(self.proto.STATUS, DriveState=int(self.state), FaultCode=int(self.fault),
                   SimTime=min(sim_time, self.sim_time_max),
                   MissedCommands=self.missed_on_wire,
                   RxErrors=min(self.rx.rejected, self.rx_errors_max))
        self._send(self.proto.TIMING, **self.timing_values)

    # ------------------------------------------------------------------ frames in
    def _classify(self, frame: Frame) -> tuple[float, ...] | None:
        """A valid VoltageCommand of this axis, or None (anything else is counted)."""
        ts, fid, data, flags = frame
        if fid in self.own_ids and not flags & self.foreign:
            if self.sent_frames.sent(fid, data):
                self.rx.own_echo += 1  # udp_multicast loops our own frames back
            else:
                self.rx.foreign_sender += 1
            return None
        self.rx_total += 1
        self.heard_ns = self.clock.now_ns()
        # real time: the kernel's stamp; lockstep: simulated time, half a period after the
        # sample the emulator waits on (the answer comes within the period by construction)
        self.rec.frame(self.sim_time + 0.5 * self.dt if self.lockstep else ts, fid, data, True,
                       bool(flags & FLAG_EXTENDED))
        if flags & (FLAG_ERROR | FLAG_REMOTE):
            self.rx.error_or_remote += 1
            return None
        if flags & self.foreign:
            self.rx.unknown_id += 1
            return None
        if fid == self.est_id:
            self._record_estimates(data)
            return None
        if fid == self.req_id:
            self._request(data)
            return None
        if fid != self.cmd_id:
            if fid in self.other_ids:
                self.rx.other_axis += 1
            else:
                self.rx.unknown_id += 1
            return None
        values = self._checked(Protocol.COMMAND, self.proto.command, data)
        if values is not None and self.reactions.watching:
            self._answered(values)
        return values

    def _checked(self, name: str, codec: Any, data: bytes) -> Any:
        """The values of a frame that passes its length, CRC, range and E2E sequence checks,
        else None (counted by reason)."""
        values, reason = accept(codec.check(data), self.e2e[name],
                                getattr(codec, "counter_index", None))
        if reason is not None:
            setattr(self.rx, reason, getattr(self.rx, reason) + 1)
            if reason not in self.first_reject:
                self.first_reject[reason] = (self.clock.now_ns() - self.wall0) * 1e-9
        return values

    def evidence(self) -> str:
        """What the emulator received instead of valid commands, for a failure's reason:
        "97 commands with a wrong CRC (first 0.0021 s after the start)"."""
        what = {"wrong_crc": "with a wrong CRC", "wrong_length": "of a wrong length",
                "out_of_range": "with a value outside the DBC range",
                "e2e_sequence": "with a repeated or out-of-sequence E2E counter"}
        parts = []
        for reason, text in what.items():
            n = getattr(self.rx, reason)
            if n:
                first = self.first_reject.get(reason)
                at = f" (first {first:.4f} s after the start)" if first is not None else ""
                parts.append(f"{n} frames {text}{at}")
        for name, text in (("stale_command", "answering an older sample"),
                           ("future_command", "answering a sample not yet sent"),
                           ("other_axis", "for another axis"),
                           ("unknown_id", "with an ID the DBC does not define")):
            n = getattr(self.rx, name)
            if n:
                parts.append(f"{n} frames {text}")
        if not parts:
            return "nothing received from a controller" if not self.rx_total else ""
        return "received: " + "; ".join(parts)

    def _record_estimates(self, data: bytes) -> None:
        values = self._checked(Protocol.ESTIMATES, self.proto.estimates, data)
        if values is None:
            return
        try:
            set_name = self.proto.estimate_set(int(values.pop("EstimateSet"))).name
        except ValueError:  # a set the DBC's value table does not name
            self.rx.out_of_range += 1
            return
        if set_name not in self._est_sets:
            return  # a set this motor kind does not publish
        signals = self.plant.estimate_sets[set_name]
        row = [self.sim_time, float(self._est_sets.index(set_name))]
        row += [float(values[sig]) for sig in signals]
        row += [0.0] * (self._est_width - len(signals))
        self.estimates.extend(row)

    def _request(self, data: bytes) -> None:
        values = self._checked(Protocol.REQUEST, self.proto.request, data)
        request = self.proto.request.index["Request"]
        if values is not None and int(values[request]) == self.proto.request_code.RESET_FAULT:
            self.reset_requested = True
            # a reset asked for after faults were injected: the controller noticed
            self.reactions.drive_request(
                sorted({i for i, _ in self.wire.log} | {i for i, _ in self.rx_wire.log}))

    # ------------------------------------------------------------------ safe state
    def _enter_safe(self, t: float, code: Any, reason: str) -> None:
        if self.state is self.S.SAFE_STATE:
            return
        self.state, self.fault = self.S.SAFE_STATE, code
        self.events.append({"at_s": round(t, 9), "event": "safe_state", "fault": code.name,
                            "reason": reason, "last_command_s": round(self.last_cmd_t, 9)})
        self._send_status(t)  # announce at once, not only at the next status period

    def _leave_safe(self, t: float) -> None:
        self.state, self.fault = self.S.RUNNING, self.F.NONE
        self.events.append({"at_s": round(t, 9), "event": "reset"})
        self._send_status(t)

    def _trip(self, x: tuple[float, ...], t: float) -> None:
        """The drive's protection at sample t: the largest phase current and speed at the
        sample and, where the plant reports them (``peak``), inside the period before it."""
        i_peak = max(abs(v) for v in self.plant.phase_currents(x))
        speed = abs(self.plant.angle_speed(x)[1])
        inside = getattr(self.plant, "peak", None)
        if inside is not None and t > 0.0:
            i_peak, speed = max(i_peak, inside[0]), max(speed, inside[1])
        if i_peak > self.i_max:
            self._enter_safe(t, self.F.OVERCURRENT,
                             f"phase current {i_peak:.1f} A above {self.i_max:.1f} A")
        elif speed > self.w_max:
            self._enter_safe(t, self.F.OVERSPEED,
                             f"speed {speed / RPM:.0f} rpm above {self.w_max / RPM:.0f} rpm")

    # ------------------------------------------------------------------ the run
    def _receive_command(self, seq: int, deadline_ns: int) -> tuple[float, ...] | None:
        """Lockstep: frames until the valid command answering ``seq`` or the deadline."""
        link, clock, delta, i_seq = self.link, self.clock, self.proto.seq_delta, self.i_answers
        while True:
            remaining = (deadline_ns - clock.now_ns()) * 1e-9
            if remaining <= 0.0:
                return None
            frame = link.recv(remaining)
            if frame is None:
                return None
            values = self._classify(frame)
            if values is None:
                continue
            d = delta(int(values[i_seq]), seq)
            if d == 0:
                return values
            if d > 0:
                self.rx.future_command += 1
            elif seq + d == 0:  # to a queued start-up offer: asked for, not stale
                self.rx.startup_answers += 1
            else:
                self.rx.stale_command += 1

    def _handshake(self, x: tuple[float, ...]) -> tuple[tuple[float, ...] | None, int]:
        """Offer sample 0 every 20 ms until the controller answers it (either may start first)."""
        clock = self.clock
        deadline = clock.now_ns() + round(self.sc.run.startup_timeout_s * 1e9)
        sent = clock.now_ns()
        while clock.now_ns() < deadline:
            self._send_status(0.0)  # INIT, periodically: a controller can watch the handshake
            self._send_sensors(0, x, 0.0)
            sent = clock.now_ns()
            first = self._receive_command(0, min(deadline, sent + 20_000_000))
            if first is not None:
                return first, sent
        return None, sent

    def run(self) -> EmulatorResult:
        clock = self.clock
        x = self.plant.initial()
        self.wall0 = clock.now_ns()
        self.cpu0 = time.process_time()
        self.latency = Durations()
        self.lateness = Durations()
        self.tick_misses = 0
        self.counts = {"used": 0, "late": 0, "disabled": 0, "saturated": 0, "misses": 0,
                       "would_miss": 0, "reoffers": 0, "emulator_misses": 0}
        self.cycle = 0
        self.loop0 = 0
        self.heard_ns = clock.now_ns()
        self.overrun = {"events": 0, "periods": 0, "worst_ns": 0}
        try:
            pending = self.pending_signal() if self.pending_signal is not None else None
            if pending is not None:  # a signal came before the run: it ends it at once
                raise Interrupted(pending)
            return self._run(x)
        except Interrupted as stop:
            return self._interrupted(stop.signum)
        except RecordError as exc:
            return self._record_failed(exc)
        except PlantError as exc:
            return self._plant_failed(exc)

    def _plant_failed(self, exc: PlantError) -> EmulatorResult:
        """The plant failed (an FMU's step): the rig's failure, not the controller's.
        Outputs off, the controller told, the records up to then kept."""
        if self.state is not self.S.SAFE_STATE:
            self.state, self.fault = self.S.SAFE_STATE, self.F.NONE
        self.events.append({"at_s": round(self.cycle * self.dt, 9), "event": "plant_error",
                            "reason": str(exc)})
        with contextlib.suppress(OSError, Interrupted):
            for _ in range(3):
                self._send_status(self.cycle * self.dt)
        return self._result("plant_error", self.rec.rows_recorded())

    def _record_failed(self, exc: RecordError) -> EmulatorResult:
        """A record could not be written (a full disk): the rig's failure, not the
        controller's. Outputs off, the controller told, the records up to then kept."""
        self.record_error = str(exc)
        mark_failed = getattr(self.rec, "mark_failed", None)
        if mark_failed is not None:  # the spools take nothing more
            mark_failed(exc)
        if self.state is not self.S.SAFE_STATE:
            self.state, self.fault = self.S.SAFE_STATE, self.F.NONE
        self.events.append({"at_s": round(self.cycle * self.dt, 9), "event": "record_error",
                            "reason": self.record_error})
        with contextlib.suppress(OSError, Interrupted):
            for _ in range(3):
                self._send_status(self.cycle * self.dt)
        return self._result("record_error", self.rec.rows_recorded())

    def _interrupted(self, signum: int) -> EmulatorResult:
        """SIGINT or SIGTERM: outputs off, the controller told, the records kept."""
        self.interrupted_by = signum
        if self.state is not self.S.SAFE_STATE:
            self.state, self.fault = self.S.SAFE_STATE, self.F.NONE
        self.events.append({"at_s": round(self.cycle * self.dt, 9), "event": "interrupted",
                            "signal": signal.Signals(signum).name})
        with contextlib.suppress(OSError, Interrupted):
            for _ in range(3):
                self._send_status(self.cycle * self.dt)
        # the periods in the trace: the signal may land between a period's trace row and
        # the loop's count of it
        return self._result("interrupted", self.rec.rows_recorded())

    def _run(self, x: tuple[float, ...]) -> EmulatorResult:
        sc, _clock = self.sc, self.clock
        if sc.run.mode == "realtime":
            return self._run_on_rig_priority(x)
        return self._run_started(x)

    def _run_on_rig_priority(self, x: tuple[float, ...]) -> EmulatorResult:
        from drive_hil.emulator.engine import timer_floor
        from drive_hil.timing import RigPriority

        with RigPriority(self.sc.run.rig_priority) as rig:
            self.sched = rig.sched
            if self.sc.run.floor_s > 0 and isinstance(self.clock, MonotonicClock):
                # the host's timer floor at this rate and priority, beside the run's own
                self.floor = timer_floor(1.0 / self.dt, self.sc.run.floor_s)
            return self._run_started(x)

    def _run_started(self, x: tuple[float, ...]) -> EmulatorResult:
        sc, clock = self.sc, self.clock
        first, sent_ns = self._handshake(x)
        if first is None:
            self.state, self.fault = self.S.SAFE_STATE, self.F.COMMAND_TIMEOUT
            why = self.evidence()
            self.events.append({"at_s": 0.0, "event": "safe_state", "fault": "COMMAND_TIMEOUT",
                                "reason": f"no controller answered within "
                                          f"{sc.run.startup_timeout_s} s"
                                          + (f" ({why})" if why else "")})
            return self._result("no_controller", 0)
        self.latency.add(clock.now_ns() - sent_ns)
        self.state = self.S.RUNNING
        self.loop0 = clock.now_ns()  # the loop's own wall time starts here
        if sc.run.mode == "realtime":
            _set_timer_slack(1)
            # the loop makes no reference cycles; the cyclic collector would only stop it for
            # milliseconds now and then to walk the growing trace and frame lists
            gc_was = gc.isenabled()
            gc.disable()
            try:
                from drive_hil.emulator.engine import run_loop

                n_done = run_loop(self, x, first, sent_ns)
            finally:
                if gc_was:
                    gc.enable()
        else:
            from drive_hil.emulator.engine import run_loop

            n_done = run_loop(self, x, first, sent_ns)
        reason = "finished"
        if self.events and any(e["event"] == "safe_state" for e in self.events):
            reason = "safe_state" if self.state is self.S.SAFE_STATE else "finished"
        if sc.run.mode == "realtime" and self.overrun_rate(n_done) > sc.run.max_overrun_rate:
            reason = "rig_overrun"  # the host could not hold the period: the rig's verdict
        # the run is over whatever its state: FINISHED tells the controller so (a latched
        # safe state keeps its FaultCode in the frame, and stays in the report)
        self.latched_at_end = self.state is self.S.SAFE_STATE
        self.state = self.S.FINISHED
        for _ in range(3):  # tell the controller; repeated in case one is lost
            self._send_status(n_done * self.dt)
        return self._result(reason, n_done)

    def _apply(self, cmd: tuple[float, ...]) -> tuple[float, ...]:
        self.last_cmd_t = self.sim_time
        c = self.counts
        c["used"] += 1
        if not cmd[self.i_enable]:
            c["disabled"] += 1
            return self.plant.outputs_off()
        ia, ib, ic = self.i_volts
        u, sat = self.plant.command(cmd[ia], cmd[ib], cmd[ic])
        c["saturated"] += sat
        return u

    def _advance(self, x: tuple[float, ...], u: tuple[float, ...], t: float,
                 step: Any) -> tuple[float, ...]:
        """Record period t..t+dt and integrate it."""
        if self.state is self.S.SAFE_STATE:
            u = self.plant.outputs_off()  # PMSM: zero voltage vector; SRM: all phases off
        if self.plant_faults.active:
            x, drift_step = self.plant_faults.plant(self.plant, x, t)
            step = drift_step or step
        t_l = self.load(t)
        self.rec.row(self.plant.trace_row(t, x, u, t_l))
        new: tuple[float, ...] = step(x, self.plant.full_input(u, t_l))
        return new

    def _result(self, exit_reason: str, n_done: int) -> EmulatorResult:
        now = self.clock.now_ns()
        wall = (now - self.wall0) * 1e-9
        loop_wall = (now - self.loop0) * 1e-9 if self.loop0 else 0.0
        self.rec.flush()
        injected = dict(self.plant_faults.injected)
        for faults in (self.wire, self.rx_wire):
            for i, v in faults.injected.items():
                injected[i] = injected.get(i, 0) + v
        safe_events = [e for e in self.events if e["event"] == "safe_state"]
        safe: SafeState = {"entered": bool(safe_events),
                "at_s": safe_events[0]["at_s"] if safe_events else None,
                "reason": safe_events[0]["reason"] if safe_events else None,
                "fault": safe_events[0]["fault"] if safe_events else None,
                "last_command_s": safe_events[0].get("last_command_s") if safe_events else None,
                "latched_at_end": (self.latched_at_end if self.latched_at_end is not None
                                   else self.state is self.S.SAFE_STATE)}
        timing = {}
        if self.sc.run.mode == "realtime":
            timing = {"VoltageCommand": self.cmd_monitor.summary()}
        if self.sc.run.mode == "realtime":  # cycles without a command: NONEWDATA
            self.e2e[Protocol.COMMAND].counts[E2EStatus.NONEWDATA] += self.cmd_monitor.no_new_data
        e2e = {n: r.summary() | {"lost": r.lost} for n, r in self.e2e.items()}
        c = self.counts
        return EmulatorResult(
            exit_reason=exit_reason, mode=self.sc.run.mode, cycles=n_done,
            sim_time_s=n_done * self.dt, wall_time_s=wall, loop_wall_time_s=loop_wall,
            tx=self.tx, rx=self.rx_total,
            commands_used=c["used"], commands_lost=self.commands_lost, commands_late=c["late"],
            deadline_misses=c["misses"], output_disabled_cycles=c["disabled"],
            voltage_saturated_cycles=c["saturated"], safe_state=safe, rx_counters=self.rx,
            e2e=e2e, latency_ns=self.latency, tick_lateness_ns=self.lateness,
            trace=self.rec.trace() if isinstance(self.rec, MemoryRecorder) else {},
            timing=timing, tick_misses=self.tick_misses, link=_link_stats(self.link),
            interrupted_by=self.interrupted_by, reoffers=c["reoffers"],
            realtime_would_miss=c["would_miss"], emulator_misses=c["emulator_misses"],
            faults_injected=injected, estimates_series=self._series(), events=self.events,
            cpu_s=time.process_time() - self.cpu0,
            frames=self.rec.frames if isinstance(self.rec, MemoryRecorder) else [],
            sensor_saturation=self.saturation,
            fault_reactions=self._final_reactions(),
            engine=(self.engine.summary() | {"sched": self.sched}
                    if self.engine is not None else {}),
            overrun=self._overrun_summary(n_done), floor=self.floor,
            record_error=self.record_error,
        )

    def _overrun_summary(self, n_done: int) -> dict[str, Any]:
        o = self.overrun
        return {"periods": o["periods"], "events": o["events"],
                "worst_late_us": round(o["worst_ns"] * 1e-3, 1),
                "rate": round(self.overrun_rate(n_done), 6),
                "max_rate": self.sc.run.max_overrun_rate}

    def _final_reactions(self) -> dict[int, dict[str, int]]:
        return self.reactions.final({i for i, _ in self.wire.log}
                                    | {i for i, _ in self.rx_wire.log})

    def _series(self) -> dict[str, np.ndarray]:
        """Estimates as columns: t (simulated, at receipt) and each signal. A row is complete
        when the last of the motor's estimate sets arrives (the sets are sent together); it
        takes the newest of each other set received before it. Vectorized: no object per
        row, whatever the run's length."""
        sets = self._est_sets
        if not sets or not self.estimates:
            return {}
        width = 2 + self._est_width
        rows = np.frombuffer(self.estimates, dtype=np.float64).reshape(-1, width)
        which = rows[:, 1].astype(np.int64)
        last = which == len(sets) - 1
        out: dict[str, np.ndarray] = {}
        for idx, name in enumerate(sets):
            mine = which == idx
            # for every row, the index of the newest row of this set up to it (-1: none yet)
            newest = np.maximum.accumulate(np.where(mine, np.arange(len(rows)), -1))
            ok = last & (newest >= 0)
            last = ok
            for j, sig in enumerate(self.plant.estimate_sets[name]):
                out[sig] = rows[newest, 2 + j]
        if not last.any():
            return {}
        series = {"t": rows[last, 0].copy()}
        for sig, col in out.items():
            series[sig] = col[last].copy()
        return series


def _link_stats(link: Any) -> dict[str, int]:
    stats = getattr(link, "stats", None)
    return dict(stats()) if callable(stats) else {}


def _progress(total: int, enabled: bool) -> Any:
    if not enabled:
        return None
    from tqdm import tqdm

    # appears only when the run lasts longer than two seconds
    return tqdm(total=total, unit="cycle", delay=2.0, mininterval=0.5, leave=False)
