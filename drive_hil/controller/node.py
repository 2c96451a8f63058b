"""The controller node: reads sensor frames, runs the control stage, answers with commands.

For each sample k it needs EncoderSample k and PhaseCurrents k (paired by SampleSeqLow), both
passing their E2E checks; it hands the complete sample to its motor kind's control stage
(:mod:`drive_hil.controller.stages`) and answers with one VoltageCommand echoing k. In real
time a sample it cannot complete (a sensor frame lost or failing E2E) gets a safe answer
instead, OutputEnable = 0, once the sample is known to be incomplete (the next sample starts,
or half a period passes), so neither side waits on it. In lockstep it answers complete samples
only: the emulator offers a sample again until its answer comes, so a bad or replayed frame
(a third node's too) is counted and ignored. In lockstep nothing here depends on wall time.
It stops when the emulator reports FINISHED (or, in lockstep, SAFE_STATE), or when the
emulator stays silent for ``run.peer_timeout_s``: every wait is bounded.

In real time it also checks the sensor frames' cycle times (CANoe-style) and its own compute
time against ``controller.compute_budget_s``, and can ask the emulator to leave its safe state
(``controller.reset_after_s``).
"""

from __future__ import annotations

import contextlib
import gc
import math
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from drive_hil.config import Scenario
from drive_hil.controller.stages import ControlStage
from drive_hil.engine_choice import requested
from drive_hil.errors import Interrupted
from drive_hil.faults import WireFaults
from drive_hil.summaries import ControllerSummary
from drive_hil.timing import (
    Clock,
    CycleMonitor,
    Durations,
    MonotonicClock,
    RigPriority,
    percentiles_us,
)
from drive_hil.wire.e2e import COUNTER_MODULO, E2EReceiver, E2EStatus, accept
from drive_hil.wire.fastlink import CompiledLink, compiled_link
from drive_hil.wire.fastlink import available as fastlink_available
from drive_hil.wire.frames import (
    FLAG_ERROR,
    FLAG_EXTENDED,
    FLAG_FD,
    FLAG_REMOTE,
    FrameLink,
    SentFrames,
    as_link,
    returns_own_frames,
)
from drive_hil.wire.protocol import Protocol

if TYPE_CHECKING:  # python-can only where a python-can bus is used: not in a node process
    import can

ZERO = (0.0, 0.0, 0.0)


@dataclass
class ControllerResult:
    exit_reason: str
    why: str
    samples: int
    commands_sent: int
    rx: int
    incomplete_samples: int
    safe_answers: int
    rx_rejected: dict[str, int]
    e2e: dict[str, dict[str, int]]
    compute_ns: Durations = field(repr=False)
    compute_overruns: int
    emulator_state: int | None
    emulator_fault: int | None
    estimates_sent: int = 0
    resets_sent: int = 0
    timing: dict[str, Any] = field(default_factory=dict)
    faults_injected: dict[int, int] = field(default_factory=dict)
    cpu_s: float = 0.0
    nonfinite_outputs: int = 0
    estimator_resets: int = 0
    safe_outputs_on_silence: int = 0
    answers_repeated: int = 0
    link: dict[str, int] = field(default_factory=dict)
    #: the control period the emulator announced (EmulatorTiming), None if never heard
    emulator_period_s: float | None = None
    #: the frame path that ran: compiled (drive_hil.wire.fastlink) or python, and why
    engine: dict[str, str] = field(default_factory=dict)

    def summary(self) -> ControllerSummary:
        return {
            "exit_reason": self.exit_reason,
            "why": self.why,
            "emulator_period_s": self.emulator_period_s,
            "engine": self.engine,
            "samples": self.samples,
            "frames": {"tx": self.commands_sent, "rx": self.rx},
            "incomplete_samples": self.incomplete_samples,
            "safe_answers": self.safe_answers,
            "rx_rejected": self.rx_rejected,
            "e2e": self.e2e,
            "compute_us": percentiles_us(self.compute_ns),
            "compute_overruns": self.compute_overruns,
            "estimates_sent": self.estimates_sent,
            "resets_sent": self.resets_sent,
            "timing": self.timing,
            "faults_injected": {str(k): v for k, v in self.faults_injected.items()},
            "cpu_s": round(self.cpu_s, 6),
            "nonfinite_outputs": self.nonfinite_outputs,
            "safe_outputs_on_silence": self.safe_outputs_on_silence,
            "estimator_resets": self.estimator_resets,
            "answers_repeated": self.answers_repeated,
            "link": self.link,
            "emulator_state": self.emulator_state,
            "emulator_fault": self.emulator_fault,
        }


class ControllerNode:
    """drive-hil's controller as a CAN node: any :class:`can.BusABC` (or frame link), the
    motor kind's control stage, and a clock."""

    def __init__(self, scenario: Scenario, bus: can.BusABC | FrameLink, stage: ControlStage,
                 clock: Clock | None = None) -> None:
        self.sc = sc = scenario
        fd = sc.run.frame_format == "fd"
        self.link = as_link(bus, fd=fd)
        self.clock = clock or MonotonicClock()
        self.stage = stage
        self.proto = p = Protocol(sc.run.axis, frame_format=sc.run.frame_format)
        # frames this node never takes: FD ones too, unless the wire contract is FD
        self.foreign = FLAG_EXTENDED if fd else FLAG_EXTENDED | FLAG_FD
        if sc.run.receive_filters:  # as early as the node knows its IDs
            self.link.set_filters(p.controller_rx_ids())
        self.dt = sc.run.control_period_s
        self.realtime = sc.run.mode == "realtime"
        # the encoder truncates to its last full count: the best angle estimate is mid-count
        self.angle_offset = 0.5 * p.angle_resolution
        self.budget_ns = round((sc.controller.compute_budget_s or 0.5 * self.dt) * 1e9)
        # real time only: lockstep must not depend on host speed, so there a sample waits
        # for its frames (the emulator's own bounded wait handles a frame that never comes)
        self.sample_timeout = min(0.005, 0.5 * self.dt) if self.realtime else None
        self.publish_every = max(1, round(sc.controller.estimate.publish_period_s / self.dt))
        # the signals by their DBC names
        enc, cur, st = p.encoder.index, p.currents.index, p.status.index
        self.i_seq, self.i_angle, self.i_speed = (enc["SampleSeq"], enc["RotorAngle"],
                                                  enc["RotorSpeed"])
        self.i_seq_low = cur["SampleSeq" if p.fd else "SampleSeqLow"]
        self.i_currents = (cur["Current_a"], cur["Current_b"], cur["Current_c"])
        self.i_state, self.i_fault = st["DriveState"], st["FaultCode"]
        self.volt_limits = [p.command.limits[f"Voltage_{ph}"] for ph in "abc"]
        self.own_ids = {p.command.frame_id, p.estimates.frame_id, p.request.frame_id}
        self.other_ids = p.all_axes_ids() - set(p.by_id)
        self.checks = {p.encoder.frame_id: (p.encoder.check, p.encoder.name),
                       p.currents.frame_id: (p.currents.check, p.currents.name),
                       p.status.frame_id: (p.status.check, p.STATUS),
                       p.timing.frame_id: (p.timing.check, p.TIMING)}
        # OutputEnable from the DBC's value table
        self.OUTPUT_ON, self.OUTPUT_OFF = int(p.output_enable.ON), int(p.output_enable.OFF)
        self.counter_index = {c.name: c.counter_index
                              for c in (p.encoder, p.currents, p.status, p.timing)}
        ti = p.timing.index
        self.i_control_period = ti["ControlPeriod"]
        #: the emulator's control period as EmulatorTiming announced it (None: not heard)
        self.emulator_period: float | None = None
        self._counters = dict.fromkeys(p.codecs, 0)
        self._counters[p.ESTIMATES] = 0
        self.wire = WireFaults(sc.faults, "command", sc.run.seed,
                               {n: c.frame_id for n, c in p.codecs.items()}
                               | {p.ESTIMATES: p.estimates.frame_id})
        self.sim_time = 0.0
        self.estimates_sent = self.resets_sent = self.sent = self.safe_answers = 0
        self.answered: int | None = None  # the newest sample answered
        self.last_command: tuple[int, tuple[float, float, float], int] | None = None
        self.answers_repeated = 0
        self.safe_state_code = int(self.proto.drive_state.SAFE_STATE)
        self.sent_frames = SentFrames()
        #: own frames can come back through this link: told apart by what was sent
        self.echoes = returns_own_frames(self.link)
        #: the process's check for a signal that came before the loop (drive_hil.signals)
        self.pending_signal: Any = None
        # the frame path in C where it is built: the sensor frames arrive checked and the
        # command is packed and sent in one call (drive_hil.wire.fastlink)
        self.engine = {"name": "python", "requested": requested(), "reason": "asked for"}
        self.checked: CompiledLink | None = None
        if self.engine["requested"] != "python":
            self._use_compiled_link()

    def _use_compiled_link(self) -> None:
        p = self.proto
        codecs = list({c.name: c for c in (p.encoder, p.currents, p.status, p.timing,
                                            p.command)}.values())
        link = compiled_link(self.link, codecs)
        if link is None:
            self.engine["reason"] = ("the compiled frame link is not built" if not
                                     fastlink_available() else
                                     f"the link {type(self.link).__name__} is not a lean one")
            return
        self.link = self.checked = link
        self.engine.update(name="compiled", reason="")
        self.command_index = codecs.index(p.command)
        ci = p.command.index
        self._cmd_slots = (len(p.command.signal_names), ci["AnswersSeq"], ci["Voltage_a"],
                           ci["Voltage_b"], ci["Voltage_c"], ci["OutputEnable"])

    # ------------------------------------------------------------------ frames out
    def _emit(self, name: str, data: bytes) -> None:
        if self.wire.active:
            frames = self.wire.sent(name, data, self.sim_time, self.clock.wall_s())
            frames += self.wire.due(self.clock.wall_s())
        else:
            frames = [(name, data)]
        for nm, d in frames:
            fid = (self.proto.estimates.frame_id if nm == Protocol.ESTIMATES
                   else self.proto.codecs[nm].frame_id)
            if self.echoes:
                self.sent_frames.add(fid, d)
            self.link.send(fid, d)

    def _next(self, name: str) -> int:
        n = self._counters[name]
        self._counters[name] = (n + 1) % COUNTER_MODULO
        return n

    def _command(self, seq: int, u: tuple[float, float, float], enable: int) -> None:
        self.last_command = (seq, u, enable)
        (la, ha), (lb, hb), (lc, hc) = self.volt_limits
        ua, ub, uc = u
        ua = la if ua < la else ha if ua > ha else ua
        ub = lb if ub < lb else hb if ub > hb else ub
        uc = lc if uc < lc else hc if uc > hc else uc
        counter = self._next(Protocol.COMMAND)
        if self.checked is not None and not self.wire.active:  # packed and sent in C
            n, i_seq, i_a, i_b, i_c, i_en = self._cmd_slots
            values = [0.0] * n
            values[i_seq], values[i_a], values[i_b], values[i_c] = seq, ua, ub, uc
            values[i_en] = enable
            self.checked.pack_send(self.command_index, counter, tuple(values))
        else:
            data = self.proto.command.pack(counter, AnswersSeq=seq, Voltage_a=ua,
                                           Voltage_b=ub, Voltage_c=uc, OutputEnable=enable)
            self._emit(Protocol.COMMAND, bytes(data))
        self.sent += 1

    def _publish_estimates(self) -> None:
        """One ControllerEstimates frame per estimate set of the stage; a set with a
        non-finite estimate is not sent (never a made-up value on the wire)."""
        codec = self.proto.estimates
        est = self.stage.estimates()
        for set_name, signals in self.stage.estimate_sets.items():
            values = {s: est[s] for s in signals}
            if not all(math.isfinite(v) for v in values.values()):
                continue
            values = {s: min(max(v, codec.limits[s][0]), codec.limits[s][1])
                      for s, v in values.items()}
            data = codec.pack(self._next(Protocol.ESTIMATES),
                              int(self.proto.estimate_set[set_name]), values)
            self._emit(Protocol.ESTIMATES, bytes(data))
            self.estimates_sent += 1

    def _safe_answer(self, seq: int) -> None:
        """Answer sample ``seq`` with the outputs off, once."""
        if self.answered != seq:
            self._command(seq, ZERO, self.OUTPUT_OFF)
            self.safe_answers += 1
        elif not self.realtime:
            self._answer_again(seq)
        self.answered = seq

    def _answer_again(self, seq: int) -> None:
        """Lockstep: the emulator offered sample ``seq`` again (its answer was late or lost):
        the same answer again, with a new E2E counter; the stage does not step twice."""
        if self.last_command is not None and self.last_command[0] == seq:
            _, u, enable = self.last_command
            self._command(seq, u, enable)
            self.answers_repeated += 1

    def _request_reset(self) -> None:
        data = self.proto.request.pack(self._next(Protocol.REQUEST),
                                       Request=int(self.proto.request_code.RESET_FAULT))
        self._emit(Protocol.REQUEST, bytes(data))
        self.resets_sent += 1

    # ------------------------------------------------------------------ the loop
    def run(self) -> ControllerResult:
        sc, link = self.sc, self.link
        dt = self.dt
        tm = sc.timing
        p = self.proto
        self.e2e = {name: E2EReceiver(max_delta_counter=3)
                    for name in (*p.sensor_names, p.STATUS, p.TIMING)}
        self.monitors = {name: CycleMonitor(cyc, tm.rel_tolerance, tm.abs_min_s, tm.abs_max_s,
                                            tm.timeout_cycles)
                         for name, cyc in (*((n, dt) for n in p.sensor_names),
                                           (p.STATUS, sc.run.status_period_s),
                                           (p.TIMING, sc.run.status_period_s))}
        self.rejected = {"unknown_id": 0, "other_axis": 0, "wrong_length": 0, "wrong_crc": 0,
                         "out_of_range": 0, "e2e_sequence": 0, "error_or_remote": 0,
                         "foreign_sender": 0, "stale_sample": 0,
                         "unpaired": 0}
        self.pending: tuple[float, ...] | None = None
        self.pending_since = 0.0
        self.last_seq: int | None = None
        self.answered = None
        self.k = 0
        self.compute = Durations()
        self.overruns = self.rx = self.samples = self.incomplete = 0
        self.nonfinite = self.silences = 0
        self.safe_on_silence = False
        # real time: no sensor frame for timeout_cycles periods is a silence
        self.sensor_silence = tm.timeout_cycles * dt
        silence_timeout = (min(sc.run.peer_timeout_s, self.sensor_silence) if self.realtime
                           else sc.run.peer_timeout_s)
        self.emu_state: int | None = None
        self.emu_fault: int | None = None
        self.safe_seen_at: float | None = None
        self.exit_reason: str | None = None
        self.interrupted_by: int | None = None
        cpu0 = time.process_time()
        self.last_heard = time.monotonic()
        #: silence counts only once the emulator was heard: before, run.startup_timeout_s
        #: (either node may start first, with any gap)
        self.heard_peer = False
        self.stage.reset()
        if self.checked is not None:
            self.checked.reset_checks()
        recv = self.checked.recv_checked if self.checked is not None else link.recv
        # drive-hil's own controller in real time runs at the rig's priority where the host
        # permits it, so that its verdicts measure its code, not the host's other load
        with RigPriority(sc.run.rig_priority if self.realtime else None) as rig:
            self.engine["sched"] = rig.sched
            self._loop(recv, silence_timeout)
        return self._result(time.process_time() - cpu0)

    def _loop(self, recv: Any, silence_timeout: float) -> None:
        gc_was = gc.isenabled()
        if self.realtime:
            gc.disable()  # no reference cycles here; no collector pauses mid-run
        try:
            pending = self.pending_signal() if self.pending_signal is not None else None
            if pending is not None:  # a signal came before the loop: it ends it at once
                raise Interrupted(pending)
            while self.exit_reason is None:
                timeout = (self.sample_timeout if self.pending is not None
                           and self.sample_timeout else silence_timeout)
                frame = recv(timeout)
                now = time.monotonic()
                if frame is None:
                    self._on_quiet(now)
                else:
                    self._on_frame(frame, now)
        except Interrupted as stop:
            self.exit_reason = "interrupted"
            self.interrupted_by = stop.signum
            with contextlib.suppress(OSError, Interrupted):  # outputs off on the way out
                if self.last_seq is not None:
                    self._command((self.last_seq + 1) % self.proto.seq_modulo, ZERO,
                                  self.OUTPUT_OFF)
        finally:
            if gc_was:
                gc.enable()

    def _on_quiet(self, now: float) -> None:
        """No frame within the wait: a sample whose currents never came, a lost peer, or
        (real time) sensor frames that stopped."""
        if (self.pending is not None and self.sample_timeout is not None
                and now - self.pending_since >= self.sample_timeout):
            # the currents of the pending sample never came: answer it safely
            self._safe_answer(int(self.pending[self.i_seq]))
            self.incomplete += 1
            self.pending = None
            return
        run = self.sc.run
        if not self.heard_peer:
            if now - self.last_heard >= run.startup_timeout_s:
                self.exit_reason = "no_emulator"
            return
        if now - self.last_heard >= run.peer_timeout_s:
            self.exit_reason = "peer_lost"
            return
        if (self.realtime and not self.safe_on_silence and self.last_seq is not None
                and now - self.last_heard >= self.sensor_silence):
            # the sensor frames stopped: switch the outputs off (answering the sample that
            # would have come next), once per silence
            self._command((self.last_seq + 1) % self.proto.seq_modulo, ZERO, self.OUTPUT_OFF)
            self.safe_on_silence = True
            self.silences += 1

    def _on_frame(self, frame: tuple[Any, ...], now: float) -> None:
        """A frame (ts, id, data, flags), or one the compiled link checked already: (ts, id,
        data, flags, index, reason, values), index -1 for a message it does not check."""
        ts, fid, data, flags = frame[:4]
        if fid in self.own_ids:
            if not self.sent_frames.sent(fid, data):  # else our own, looped back
                self.rejected["foreign_sender"] += 1  # another controller on this axis
            return
        self.rx += 1
        if flags & (FLAG_ERROR | FLAG_REMOTE):
            self.rejected["error_or_remote"] += 1
            return
        entry = self.checks.get(fid)
        if entry is None or flags & self.foreign:
            self.rejected["other_axis" if fid in self.other_ids else "unknown_id"] += 1
            return
        check, name = entry
        if self.realtime:
            self.monitors[name].frame(ts)
        if len(frame) > 4 and frame[4] >= 0:
            values, reason = frame[6], frame[5]
        else:
            values, reason = accept(check(data), self.e2e[name], self.counter_index[name])
        if reason is not None:
            self.rejected[reason] += 1
        else:  # only a genuine frame keeps the peer alive
            self.last_heard = now
            self.heard_peer = True
            self.safe_on_silence = False
        if name == Protocol.STATUS:
            if values is not None:
                self._on_status(values, now)
        elif name == Protocol.TIMING:
            if values is not None:
                self.emulator_period = float(values[self.i_control_period])
        elif name == Protocol.SENSOR:  # FD: the whole sample in one frame
            if values is not None and not self._stale(int(values[self.i_seq])):
                self._control(values, values)
        elif name == Protocol.ENCODER:
            # else rejected (corrupt, repeated, out of sequence, or an older sample)
            if values is not None and not self._stale(int(values[self.i_seq])):
                if self.pending is not None:  # its currents never came
                    self._safe_answer(int(self.pending[self.i_seq]))
                    self.incomplete += 1
                self.pending = values
                self.pending_since = now
        else:
            self._on_currents(values)

    def _on_status(self, values: tuple[float, ...], now: float) -> None:
        states = self.proto.drive_state
        self.emu_state, self.emu_fault = int(values[self.i_state]), int(values[self.i_fault])
        if self.emu_state == states.FINISHED:
            self.exit_reason = "finished"
        elif self.emu_state == states.SAFE_STATE:
            if not self.realtime:
                self.exit_reason = "emulator_safe_state"
                return
            if self.safe_seen_at is None:
                self.safe_seen_at = now
            reset_after = self.sc.controller.reset_after_s
            if reset_after is not None and now - self.safe_seen_at >= reset_after:
                self._request_reset()
                self.safe_seen_at = now  # ask again later if it stays
        else:
            self.safe_seen_at = None

    def _stale(self, seq: int) -> bool:
        """A sample older than the newest one taken, or a copy of the one waiting for its
        currents: a replayed frame (its E2E counter can pass by chance after a gap). It is
        counted (``stale_sample``) and never reaches the laws, nor displaces the genuine
        sample. In lockstep the sample answered last may come again: offered again."""
        newest = int(self.pending[self.i_seq]) if self.pending is not None else self.last_seq
        if newest is None:
            return False
        d = self.proto.seq_delta(seq, newest)
        if d < 0 or (d == 0 and (self.realtime or self.pending is not None)):
            self.rejected["stale_sample"] += 1
            return True
        return False

    def _stale_currents(self, values: tuple[float, ...]) -> bool:
        """Currents of an older sample than the one waiting (or, with none waiting, than the
        last one answered): a replay, ignored like :meth:`_stale`."""
        ref = (int(self.pending[self.i_seq]) if self.pending is not None
               else self.last_seq)
        if ref is None:
            return False
        mask = self.proto.seq_low_mask
        back = (ref - int(values[self.i_seq_low])) & mask
        if (0 < back <= mask // 2) or (back == 0 and self.pending is None):
            self.rejected["stale_sample"] += 1
            return True
        return False

    def _on_currents(self, values: tuple[float, ...] | None) -> None:
        pending = self.pending
        if values is None and (pending is None or not self.realtime):
            # a rejected frame (counted): a copy of a sample already answered, noise, or in
            # lockstep a spoiled copy that the emulator offers again; the pairing waits for
            # the genuine currents, so a third node's bad frames never change the run
            return
        if values is not None and self._stale_currents(values):
            return
        mask = self.proto.seq_low_mask
        if (values is not None and pending is not None
                and (int(pending[self.i_seq]) & mask) == int(values[self.i_seq_low])):
            self._control(pending, values)
            return
        if not self.realtime:
            # lockstep: currents that complete no waiting sample (a replay, or a sample whose
            # EncoderSample was lost) are ignored; the emulator offers the sample again, and
            # nothing here answers a sample before both its frames came
            assert values is not None
            self.rejected["unpaired"] += 1
            return
        # real time: this sample cannot be completed; answer it safely if we know which it is
        if pending is not None:
            seq = int(pending[self.i_seq])
        elif (values is not None and self.last_seq is not None
              and ((self.last_seq + 1) & mask) == int(values[self.i_seq_low])):
            seq = (self.last_seq + 1) % self.proto.seq_modulo
        else:
            seq = -1
        if seq >= 0 and self.answered != seq:
            self._safe_answer(seq)
            self.last_seq = seq
        self.incomplete += 1
        self.pending = None

    def _control(self, sample: tuple[float, ...], currents: tuple[float, ...]) -> None:
        """One complete sample through the stage, and its command."""
        seq = int(sample[self.i_seq])
        if seq == self.answered and not self.realtime:  # offered again
            self.pending = None
            self._answer_again(seq)
            return
        t0 = self.clock.now_ns()
        k = seq if self.last_seq is None else self.k + self.proto.seq_delta(seq, self.last_seq)
        self.k, self.last_seq = k, seq
        self.sim_time = k * self.dt
        self.pending = None
        if self.emu_state == self.safe_state_code:
            # the drive's outputs are off: the laws start afresh each sample instead of
            # winding up, so that leaving the safe state (a reset) is bumpless
            self.stage.reset()
        ia, ib, ic = self.i_currents
        u = self.stage.step(k, sample[self.i_angle] + self.angle_offset, sample[self.i_speed],
                            (currents[ia], currents[ib], currents[ic]))
        if math.isfinite(u[0] + u[1] + u[2]):
            self._command(seq, u, self.OUTPUT_ON)
        else:  # never a silent wrong command: switch the outputs off, count it, go on
            self._command(seq, ZERO, self.OUTPUT_OFF)
            self.nonfinite += 1
            self.stage.reset()
        self.answered = seq
        spent = self.clock.now_ns() - t0
        self.compute.add(spent)
        if spent > self.budget_ns:
            self.overruns += 1
        self.samples += 1
        if self.stage.publishes and k % self.publish_every == 0:
            self._publish_estimates()

    def _why(self) -> str:
        """Why the controller stopped, in words (empty when the run finished)."""
        run, reason = self.sc.run, self.exit_reason
        if reason == "no_emulator":
            return (f"no emulator heard within {run.startup_timeout_s:g} s (axis "
                    f"{run.axis}: no valid EncoderSample, PhaseCurrents or EmulatorStatus)")
        if reason == "peer_lost":
            return f"the emulator went silent for {run.peer_timeout_s:g} s"
        if reason == "emulator_safe_state":
            return "the emulator latched its safe state (lockstep ends there)"
        return ""

    def _result(self, cpu_s: float) -> ControllerResult:
        if self.checked is not None:
            self.checked.merge_e2e(self.e2e)
        timing = {n: m.summary() for n, m in self.monitors.items()} if self.realtime else {}
        if self.realtime:  # a cycle without a frame is AUTOSAR's NONEWDATA, counted per message
            for n, mon in self.monitors.items():
                self.e2e[n].counts[E2EStatus.NONEWDATA] += mon.no_new_data
        return ControllerResult(
            exit_reason=self.exit_reason or "peer_lost", why=self._why(),
            samples=self.samples,
            commands_sent=self.sent, rx=self.rx, incomplete_samples=self.incomplete,
            safe_answers=self.safe_answers, rx_rejected=self.rejected,
            e2e={n: r.summary() | {"lost": r.lost} for n, r in self.e2e.items()},
            compute_ns=self.compute, compute_overruns=self.overruns if self.realtime else 0,
            emulator_state=self.emu_state, emulator_fault=self.emu_fault,
            estimates_sent=self.estimates_sent, resets_sent=self.resets_sent, timing=timing,
            faults_injected=dict(self.wire.injected), cpu_s=cpu_s,
            nonfinite_outputs=self.nonfinite, safe_outputs_on_silence=self.silences,
            estimator_resets=self.stage.estimator_resets(),
            answers_repeated=self.answers_repeated,
            link=dict(self.link.stats()) if callable(getattr(self.link, "stats", None)) else {},
            emulator_period_s=self.emulator_period, engine=dict(self.engine),
        )
