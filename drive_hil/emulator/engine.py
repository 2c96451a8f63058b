"""The real-time tick engines of the emulator node: one compiled, one pure Python.

Both run the same tick (docs/timing.md, "The real-time tick"): at tick k, drain the commands
that came, integrate the period k-1..k with the command applied, choose the command for
k..k+1 (the newest valid one, zero-order hold otherwise), check the trips, publish sample k.
Both own the rig's overruns the same way:

- **An overrun** is a tick that wakes more than one period after its deadline. The engine goes
  back to wall time: the periods whose deadlines passed unserved are integrated with the held
  command and recorded, so simulated time stays on wall time, and each is counted
  (``overrun_periods``: a 150 ms stall at 2 kHz is 300).
- **The controller is never charged for it.** A sample the rig published late, or never, is
  the emulator's miss (``emulator_misses``): it neither counts against the controller's
  deadline nor moves the watchdog.

``DRIVE_HIL_ENGINE`` picks one: ``auto`` (the default: compiled where it is built and the run
allows it), ``compiled`` or ``python``. The compiled engine (``_rtengine``, C, built by ``pip
install`` where a compiler is found) takes runs on drive-hil's lean links (udp_multicast,
socketcan) with a PMSM or SRM plant and no sensor, plant or command-side fault; any other run
(among them a lockstep run whose controller silences its commands) takes the Python engine,
and the report's ``engine`` says which ran and why.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from drive_hil.engine_choice import requested
from drive_hil.errors import ConfigError
from drive_hil.timing import Durations
from drive_hil.wire.e2e import E2EStatus

#: the engines drive an EmulatorNode (drive_hil.emulator.node), which imports this module
EmulatorNode = Any

try:  # the optional extension
    import drive_hil.emulator._rtengine as _compiled
except ImportError as exc:  # no compiler at install time: the Python engine
    _compiled = None  # type: ignore[assignment]
    _IMPORT_ERROR = str(exc)
else:
    _IMPORT_ERROR = ""


def compiled_module() -> Any:
    """The compiled engine's module, or None where it was not built."""
    return _compiled


def compiled_status() -> tuple[bool, str]:
    """(built, why not)."""
    if _compiled is None:
        return False, f"the compiled engine is not built ({_IMPORT_ERROR})"
    return True, ""


@dataclass(frozen=True)
class EngineChoice:
    name: str  # "compiled" or "python"
    requested: str
    reason: str  # why this one ("" when it is the one asked for and nothing stood in the way)

    def summary(self) -> dict[str, str]:
        return {"name": self.name, "requested": self.requested, "reason": self.reason}


def choose(node: EmulatorNode) -> EngineChoice:
    """The engine for this run: compiled where built, asked for and able to run it."""
    want = requested()
    if want == "python":
        return EngineChoice("python", want, "asked for")
    built, why = compiled_status()
    if not built:
        return EngineChoice("python", want, why)
    unable = compiled_cannot_run(node)
    if unable:
        return EngineChoice("python", want, unable)
    return EngineChoice("compiled", want, "")


def compiled_cannot_run(node: EmulatorNode) -> str:
    """Why the compiled engine cannot run this node's run ("" when it can)."""
    from drive_hil.timing import MonotonicClock
    from drive_hil.wire.mcast import McastLink
    from drive_hil.wire.socketcan import SocketcanLink

    if node.sc.motor.kind not in ("pmsm", "srm"):
        return f"the compiled engine has no {node.sc.motor.kind} plant"
    if not node.sc.inverter.ideal:
        return "dead time or device drops (the Python engine models them)"
    if node.sc.load.passive:
        return f"a passive load ({node.sc.load.kind}: the Python engine models it)"
    if type(node.clock) is not MonotonicClock:
        return "an injected clock (the compiled engine keeps the host's monotonic clock)"
    if not isinstance(node.link, McastLink | SocketcanLink):
        return (f"the link {type(node.link).__name__} (the compiled engine runs on "
                "drive-hil's udp_multicast and socketcan links)")
    if node.wire.active or node.rx_wire.active or node.plant_faults.active:
        return "faults are injected (the Python engine applies them)"
    if node.sc.run.mode == "lockstep" and silence_windows(node.sc.faults):
        # the controller silences its commands: the Python engine gives those samples up
        return "a silence in lockstep (the Python engine gives its samples up)"
    from drive_hil.records import StreamRecorder

    if not isinstance(node.rec, StreamRecorder):
        return "records in memory (the compiled engine streams them to spool files)"
    return ""


def run_loop(node: EmulatorNode, x: tuple[float, ...], first: tuple[float, ...],
             first_sent_ns: int) -> int:
    """Run the scenario's loop (real time or lockstep) in the chosen engine; returns the
    periods run."""
    choice = choose(node)
    node.engine = choice
    if choice.name == "compiled":  # the compiled engine runs either mode
        return CompiledEngine(node).run(x, first, first_sent_ns)
    engine = PythonEngine(node)
    if node.sc.run.mode == "realtime":
        return engine.run(x, first, first_sent_ns)
    return engine.lockstep(x, first, first_sent_ns)


# ----------------------------------------------------------------------------- Python


class PythonEngine:
    """The real-time loop in Python: the reference the compiled engine is held to."""

    def __init__(self, node: EmulatorNode) -> None:
        self.node = node

    def run(self, x: tuple[float, ...], first: tuple[float, ...],  # noqa: C901
            first_sent_ns: int) -> int:
        # complexity 37 (radon), allowed: the tick loop is one function so that its state
        # stays in fast locals (a call per branch would cost the real-time budget)
        node = self.node
        sc, clock, dt, link = node.sc, node.clock, node.dt, node.link
        modulo, delta, i_seq = node.proto.seq_modulo, node.proto.seq_delta, node.i_answers
        n = sc.cycles
        status_every = max(1, round(sc.run.status_period_s / dt))
        watchdog = sc.run.watchdog_periods
        period_ns = round(dt * 1e9)
        spin_ns = round(sc.run.spin_us * 1e3)
        step = node.plant.stepper()
        bar = node.progress_bar(n)
        counts = node.counts
        sent = [0] * modulo  # publication time of each sample, by seq; 0: not published
        lost_mark = bytearray(modulo)  # counted lost at its tick: its late answer takes it back
        sent[0] = first_sent_ns
        u = node._apply(first)
        newest = 0  # newest sample answered by a valid command: the handshake answered 0
        newest_cmd: tuple[float, ...] | None = first
        applied = -1  # so that tick 1 applies it as the answer to sample 0
        no_new = 0
        t0 = clock.now_ns()
        due = t0
        reset_after = sc.run.watchdog_periods  # ticks a reset must hold before re-arming
        # frames carry wall-clock stamps (the kernel's where the link has them): the offset
        # puts them on this clock, so a command's lateness is its arrival against its deadline
        wall_to_clock = clock.now_ns() - round(clock.wall_s() * 1e9)
        # a sample published later than this after its tick is the emulator's lateness
        late_publication_ns = period_ns // 2
        k = 1
        while k <= n:
            node.cycle = k - 1
            due += period_ns
            heard_cmd = False  # a valid command frame came in this tick (of any sample)
            while True:  # until tick k take commands as they come, and drain the bus even
                # when this tick is late: a late emulator must not leave commands unread
                now = clock.now_ns()
                rem = due - now - spin_ns
                frame = link.recv(rem * 1e-9 if rem > 0 else 0.0)
                if frame is None:
                    if rem <= 0:
                        break
                    continue
                rx_ns = round(frame[0] * 1e9) + wall_to_clock
                read_ns = clock.now_ns()
                if not read_ns - 1_000_000_000 < rx_ns <= read_ns:
                    rx_ns = read_ns  # no usable stamp: the time it was read
                cmd = node._classify(frame)
                if cmd is None:
                    continue
                node.cmd_monitor.frame(rx_ns * 1e-9)
                heard_cmd = True
                d = delta(int(cmd[i_seq]), (k - 1) % modulo)
                if d > 0:
                    node.rx.future_command += 1
                    continue
                answered = k - 1 + d
                if answered < 0:
                    node.rx.stale_command += 1
                    continue
                sent_ns = sent[answered % modulo]
                fresh = answered > newest or newest_cmd is None
                # the latency of the first answer to a published sample only: a repeated
                # answer, or one to a sample the rig never published, has no send time
                if sent_ns > 0 and fresh:
                    node.latency.add(max(0, rx_ns - sent_ns))
                    # the answer to j is due at tick j+1; when the emulator published sample
                    # j more than half a period late (its miss), a period after publication
                    published_late = sent_ns - (t0 + answered * period_ns)
                    due_ns = t0 + (answered + 1) * period_ns + (
                        published_late if published_late > late_publication_ns else 0)
                    if rx_ns > due_ns:
                        counts["late"] += 1
                if fresh and lost_mark[answered % modulo]:  # late, not lost: counted late
                    lost_mark[answered % modulo] = 0
                    node.commands_lost -= 1
                if fresh:
                    newest, newest_cmd = answered, cmd
                elif answered == 0:  # to a queued start-up offer: asked for, not stale
                    node.rx.startup_answers += 1
                else:
                    node.rx.stale_command += 1
            if spin_ns:
                while clock.now_ns() < due:
                    pass
            late = clock.now_ns() - due
            node.lateness.add(late if late > 0 else 0)
            if late > period_ns:
                # the rig's overrun: back to wall time (see the module's docstring)
                m = min(late // period_ns, n - k)
                node.tick_misses += 1
                node.overrun["events"] += 1
                node.overrun["periods"] += late // period_ns
                node.overrun["worst_ns"] = max(node.overrun["worst_ns"], late)
                for j in range(m):
                    node.sim_time = (k - 1 + j) * dt
                    x = node._advance(x, u, (k - 1 + j) * dt, step)
                    sent[(k + j) % modulo] = 0
                    node.cycle = k + j
                k += m
                due += m * period_ns
            if node.wire.active:
                node._flush_delayed()
            t_prev = (k - 1) * dt
            node.sim_time = t_prev
            x = node._advance(x, u, t_prev, step)
            node.cycle = k  # periods recorded
            t = k * dt
            node.sim_time = t
            if k == n:
                break
            # the command for k..k+1: the newest valid one (zero-order hold otherwise)
            prev_sent = sent[(k - 1) % modulo]
            rig_late = (prev_sent == 0
                        or prev_sent > t0 + (k - 1) * period_ns + late_publication_ns)
            if newest != k - 1:  # sample k-1 not answered by its deadline: whose fault?
                counts["emulator_misses" if rig_late else "misses"] += 1
            if newest_cmd is not None and newest > applied:
                u = node._apply(newest_cmd)
                applied = newest
                no_new = 0
            elif not rig_late or not heard_cmd:
                # only a sample published on time is the controller's miss; a period the
                # rig was late in that brought no command at all still counts for the
                # watchdog (a silent controller is silent however late the rig is)
                no_new += 1
                if not rig_late:
                    node.commands_lost += 1
                    lost_mark[(k - 1) % modulo] = 1
                if no_new >= watchdog:
                    why = node.evidence()
                    node._enter_safe(t, node.F.COMMAND_TIMEOUT,
                                     f"no valid command for {watchdog} periods"
                                     + (f" ({why})" if why else ""))
            node._trip(x, t)
            if node.reset_requested:
                node.reset_requested = False
                if node.state is node.S.SAFE_STATE:
                    node._leave_safe(t)
                    no_new = -reset_after  # the controller needs a moment to answer again
                    # never resurrect the command held when the fault came: start from zero
                    # voltage and take only commands newer than now
                    u = node.plant.outputs_off()
                    applied = newest
            if k % status_every == 0:
                node._send_status(t)
            node._send_sensors(k % modulo, x, t)
            sent[k % modulo] = clock.now_ns()
            lost_mark[k % modulo] = 0
            if bar is not None and k & 255 == 0:
                bar.update(256)
            k += 1
        if bar is not None:
            bar.close()
        node.final_state = x
        # commands never received are the misses that did not come late
        node.commands_lost = max(0, counts["misses"] - counts["late"])
        return n


    # -- lockstep
    def lockstep(self, x: tuple[float, ...], first: tuple[float, ...], sent_ns: int) -> int:
        """The lockstep loop: publish sample k, await its answer, integrate one period."""
        node = self.node
        sc, dt = node.sc, node.dt
        modulo = node.proto.seq_modulo
        n = sc.cycles
        status_every = max(1, round(sc.run.status_period_s / dt))
        step = node.plant.stepper()
        bar = node.progress_bar(n)
        u = node._apply(first)
        n_done = n
        silences = silence_windows(sc.faults)
        watchdog = sc.run.watchdog_periods
        no_new = 0  # samples in a row whose command was given up (the watchdog, in periods)
        silenced = False
        for k in range(n):
            node.cycle = k
            t = k * dt
            node.sim_time = t
            if k:
                if k % status_every == 0:
                    node._send_status(t)
                node._send_sensors(k % modulo, x, t)
                if node.wire.active:
                    node._flush_delayed()
                was_silenced, silenced = silenced, any(a <= t < b for a, b in silences)
                if was_silenced and not silenced:
                    # the peer's silence counts from the end of the injected one
                    node.heard_ns = max(node.heard_ns, node.clock.now_ns())
                cmd = self._await_answer(k, x, t, SILENCED_OFFERS if silenced else None)
                if cmd is not None:
                    u = node._apply(cmd)
                    no_new = 0
                elif node.state is not node.S.SAFE_STATE:
                    # given up: no answer can come while the scenario silences the frames;
                    # the held command stays applied (zero-order hold), the watchdog counts
                    no_new += 1
                    node.commands_lost += 1
                    node.counts["misses"] += 1
                    if no_new >= watchdog:
                        node._enter_safe(t, node.F.COMMAND_TIMEOUT,
                                         f"no valid command for {watchdog} periods")
            node._trip(x, t)
            if node.state is node.S.SAFE_STATE:  # lockstep: the run ends here
                n_done = k
                break
            x = node._advance(x, u, t, step)
            node.cycle = k + 1  # periods recorded: an interruption from here keeps k + 1
            if bar is not None and k & 255 == 0:
                bar.update(256 if k else 1)
        if bar is not None:
            bar.close()
        return n_done

    def _await_answer(self, k: int, x: tuple[float, ...], t: float,
                      give_up_after: int | None = None) -> tuple[float, ...] | None:
        """Lockstep: the valid command answering sample k, however long the controller takes.

        A sample whose answer has not come within ``run.command_timeout_s`` is offered again
        (the same sample, new E2E counters; drive-hil's controller answers a repeated sample
        with the answer it gave, so a slow or stopped controller changes nothing but the wall
        time). Only total silence of ``run.peer_timeout_s`` (PEER_LOST), or
        ``run.watchdog_periods`` offers answered by nothing valid (COMMAND_INVALID), end the
        run in the safe state. Inside a silence the scenario injects (of the sensor frames or
        of the commands), the sample is given up (None) after ``give_up_after`` offers, and
        silence is no peer's loss: the run's own time goes on, and the watchdog judges in
        periods."""
        node = self.node
        clock, run = node.clock, node.sc.run
        seq = k % node.proto.seq_modulo
        timeout_ns = round(run.command_timeout_s * 1e9)
        first_ns = clock.now_ns()
        invalid_offers = offers = 0
        while True:
            offer_ns = clock.now_ns()
            cmd = node._receive_command(seq, offer_ns + timeout_ns)
            now = clock.now_ns()
            offers += 1
            if cmd is not None:
                lat = now - first_ns
                node.latency.add(lat)
                if lat > node.period_ns:  # what a real-time run at this period would miss
                    node.counts["would_miss"] += 1
                return cmd
            if give_up_after is not None:
                if offers >= give_up_after:
                    return None
            elif now - node.heard_ns >= run.peer_timeout_s * 1e9:
                node.commands_lost += 1
                node._enter_safe(t, node.F.PEER_LOST, f"the controller was silent for "
                                 f"{run.peer_timeout_s:g} s (no frame at all)")
                return None
            if node.heard_ns > offer_ns:  # it answered, but nothing valid for this sample
                invalid_offers += 1
                if invalid_offers >= run.watchdog_periods:
                    node.commands_lost += 1
                    why = node.evidence()
                    node._enter_safe(t, node.F.COMMAND_INVALID, f"no valid command answering "
                                     f"sample {k} in {invalid_offers} offers"
                                     + (f" ({why})" if why else ""))
                    return None
            node.counts["reoffers"] += 1
            if node.wire.active:  # the delayed frames whose time came while it waited
                node._flush_delayed()
            node._send_sensors(seq, x, t)



#: lockstep, inside an injected silence: offers of a sample before it is given up (no
#: valid answer can come; the re-offer shows a controller it was not forgotten)
SILENCED_OFFERS = 2


#: fault kinds that, at probability 1, leave no frame they hit usable
_SPOILING = ("drop", "corrupt", "wrong_crc")


def silence_windows(faults: Any) -> list[tuple[float, float]]:
    """The simulated-time windows in which the scenario silences or spoils every sensor
    frame or every command (silence; drop, corrupt, wrong_crc with probability 1): no
    sample there can be answered, however often it is offered."""
    from drive_hil.faults import targets_of

    sample = {"EncoderSample", "PhaseCurrents", "SensorSample", "VoltageCommand"}
    return [(f.start_s, f.end_s) for f in faults
            if (f.kind == "silence" or (f.kind in _SPOILING and f.probability >= 1.0))
            and sample & set(targets_of(f))]


# ----------------------------------------------------------------------------- compiled

_REASONS = ("wrong_length", "wrong_crc", "out_of_range", "e2e_sequence", "stale_command",
            "future_command", "foreign_sender", "startup_answers")
_COUNTS = ("used", "late", "disabled", "saturated", "misses", "emulator_misses")
_LOADS = {"none": 0, "constant": 1, "step": 2, "random": 3}


def plant_params(kind: str, par: Any) -> tuple[float, ...]:
    """A parameter dataclass as the compiled plant takes it, in its order."""
    from drive_hil.models.srm import PHASE_SHIFT

    if kind == "pmsm":
        return (float(par.n_p), par.r_s, par.l_d, par.l_q, par.psi_m, par.b, par.j)
    return (float(par.n_r), par.r, par.psi_s, par.a0, par.a1, par.a2, par.a3, par.b, par.j,
            PHASE_SHIFT)


def engine_config(node: EmulatorNode) -> dict[str, Any]:
    """What the compiled engine needs of a node, its link and its plant (signals by name)."""
    from drive_hil.timing import Durations
    from drive_hil.wire.fastlink import layout, link_config

    sc, p, plant = node.sc, node.proto, node.plant
    link: Any = node.link
    cfg = link_config(link) | {"fd_frames": int(p.fd), "foreign_mask": int(node.foreign)}
    ci, ei = p.command.index, p.encoder.index
    cfg.update(command=layout(p.command), encoder=layout(p.encoder),
               ci_answers=ci["AnswersSeq"], ci_va=ci["Voltage_a"], ci_vb=ci["Voltage_b"],
               ci_vc=ci["Voltage_c"], ci_enable=ci["OutputEnable"], ei_seq=ei["SampleSeq"],
               ei_angle=ei["RotorAngle"], ei_speed=ei["RotorSpeed"],
               ei_status=ei["EncoderStatus"])
    cur = p.currents
    if p.fd:
        cfg.update(ei_ia=ei["Current_a"], ei_ib=ei["Current_b"], ei_ic=ei["Current_c"],
                   ei_vdc=ei["DcLinkVoltage"], ei_time=ei["SampleTime"],
                   v_dc_wire=node.v_dc_wire, sample_time_max=node.sample_time_max,
                   enc_counter=node.counters[p.SENSOR], cur_counter=0)
    else:
        ui = cur.index
        cfg.update(currents=layout(cur), ui_seq=ui["SampleSeqLow"], ui_ia=ui["Current_a"],
                   ui_ib=ui["Current_b"], ui_ic=ui["Current_c"],
                   enc_counter=node.counters[p.ENCODER], cur_counter=node.counters[p.CURRENTS])
    speed_lo, speed_hi = p.encoder.limits["RotorSpeed"]
    cur_lo, cur_hi = cur.limits["Current_a"]
    if cur.limits["Current_b"] != (cur_lo, cur_hi) or cur.limits["Current_c"] != (cur_lo,
                                                                                  cur_hi):
        raise ConfigError("the compiled engine needs one range for the three currents")
    own = tuple(sorted(node.own_ids))
    cfg.update(angle_res=p.angle_resolution, encoder_counts=p.encoder_counts,
               seq_modulo=p.seq_modulo, seq_low_mask=p.seq_low_mask,
               status_saturated=node.status_saturated, speed_lo=speed_lo, speed_hi=speed_hi,
               cur_lo=cur_lo, cur_hi=cur_hi, own_ids=own)
    params = plant_params(sc.motor.kind, plant.params)
    ld = sc.load
    table = node.load._table
    cfg.update(motor=sc.motor.kind, params=params, dt=node.dt, substeps=sc.plant.substeps,
               v_dc=node.v_dc, safe_open=int(sc.plant.safe_state == "open"),
               load=(_LOADS[ld.kind], float(getattr(ld, "torque_nm", 0.0)),
                     float(ld.start_s), float(ld.end_s), float(getattr(ld, "hold_s", 1.0)),
                     b"" if table is None else np.ascontiguousarray(table, "<f8").tobytes()))
    st, ti = p.status.index, p.timing.index
    timing_values = [0.0] * len(p.timing.signal_names)
    for name, v in node.timing_values.items():
        timing_values[ti[name]] = float(v)
    cfg.update(status=layout(p.status), timing=layout(p.timing), si_state=st["DriveState"],
               si_fault=st["FaultCode"], si_time=st["SimTime"], si_missed=st["MissedCommands"],
               si_rx=st["RxErrors"], state_running=int(node.S.RUNNING),
               state_safe=int(node.S.SAFE_STATE), fault_none=int(node.F.NONE),
               fault=int(node.fault), status_counter=node.counters[p.STATUS],
               timing_counter=node.counters[p.TIMING], timing_values=tuple(timing_values),
               sim_time_max=node.sim_time_max, missed_max=float(node.missed_max),
               rx_errors_max=float(node.rx_errors_max), lost_base=node.commands_lost,
               rejected_base=node.rx.rejected, missed_on_wire=node.missed_on_wire)
    rec = node.rec
    rec.flush()  # what the recorder holds goes first; the engine's writer appends the rest
    cfg.update(frames_fd=rec._ff.fileno(), rows_fd=rec._tf.fileno())
    tm = sc.timing
    rx = node.e2e[p.COMMAND]
    cfg.update(n=sc.cycles, period_ns=round(node.dt * 1e9), spin_ns=round(sc.run.spin_us * 1e3),
               status_every=max(1, round(sc.run.status_period_s / node.dt)),
               watchdog=sc.run.watchdog_periods, reset_after=sc.run.watchdog_periods,
               i_max=node.i_max, w_max=node.w_max,
               # about a second of records at 20 kHz: the writer thread drains every 2 ms
               frames_cap=1 << 16, rows_cap=1 << 15,
               dur_bins=Durations.BINS, dur_inv_log_ratio=1.0 / np.log(Durations.RATIO),
               mon_rel_tolerance=tm.rel_tolerance,
               mon_abs_min=-1.0 if tm.abs_min_s is None else tm.abs_min_s,
               mon_abs_max=-1.0 if tm.abs_max_s is None else tm.abs_max_s,
               mon_timeout_cycles=float(tm.timeout_cycles),
               e2e_max_delta=rx.max_delta_counter, lockstep=int(sc.run.mode == "lockstep"),
               command_timeout_s=sc.run.command_timeout_s, peer_timeout_s=sc.run.peer_timeout_s,
               e2e_last=-1 if rx.last_counter is None else rx.last_counter,
               e2e_candidate=-1 if rx.candidate is None else rx.candidate)
    return cfg


class _EngineLink:
    """The node's link while the compiled engine runs: what Python sends goes out through
    the engine (so that the engine knows its echo); receiving is the engine's."""

    def __init__(self, link: Any, engine: Any) -> None:
        self.inner, self.engine = link, engine

    def send(self, can_id: int, data: bytes) -> None:
        self.engine.send(can_id, bytes(data))

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)


class CompiledEngine:
    """Drives the compiled loop: handles its events and merges its counters into the node."""

    def __init__(self, node: EmulatorNode) -> None:
        self.node = node
        self.eng = _compiled.Engine(engine_config(node))
        self._rx_seen = 0

    def run(self, x: tuple[float, ...], first: tuple[float, ...], first_sent_ns: int) -> int:
        node, eng = self.node, self.eng
        from drive_hil.wire import mcast

        link = node.link
        if isinstance(link, mcast.McastLink):
            for datagram in link._sent:  # sent before the loop: their echoes may still come
                eng.remember(datagram)
        u = node._apply(first)
        self._base = {k: node.counts[k] for k in _COUNTS}
        self._lost_base = node.commands_lost
        self._reasons = dict.fromkeys(_REASONS, 0)
        self._py_rejected = 0
        eng.start(tuple(x), tuple(u), tuple(first), node.clock.now_ns(), first_sent_ns)
        node.link = _EngineLink(link, eng)
        # EmulatorStatus goes out from the engine, with its counters
        node.status_sender = lambda t: eng.send_status(t, int(node.state), int(node.fault))
        bar = node.progress_bar(node.sc.cycles)
        try:
            while True:
                code, payload = eng.run()
                if code == _compiled.EV_DONE:
                    break
                if code == _compiled.EV_FRAME:
                    ts, fid, data, flags, sim_time = payload
                    node.sim_time = sim_time
                    self._frame((ts, fid, data, flags))
                elif code == _compiled.EV_RAW:
                    ts, datagram, sim_time = payload
                    node.sim_time = sim_time
                    self._raw(ts, datagram)
                elif code == _compiled.EV_SAFE:
                    self._safe(*payload)
                elif code == _compiled.EV_RESET:
                    self._pull()
                    node._leave_safe(payload[0])
                elif code == _compiled.EV_CLIPPED:
                    bits, t = payload
                    if bits & 1:
                        node._saturated("RotorSpeed", t)
                    if bits & 2:
                        node._saturated("Current", t)
                elif code == _compiled.EV_WRITE_ERROR:
                    raise self._write_error(payload)
                elif code == _compiled.EV_SEND_ERROR:
                    raise OSError(payload[0], payload[1])
        finally:
            node.link = link
            node.status_sender = None
            written = eng.close_records()
            rec = node.rec  # what the writer thread wrote, whatever ended the loop
            rec.frame_count += written[0]
            rec.row_count += written[1]
            self._pull(final=True)
            if bar is not None:
                bar.update(node.cycle)
                bar.close()
        if written[2]:
            import os

            raise self._write_error((written[2], written[3], os.strerror(written[2])))
        return int(payload[0])

    def _write_error(self, payload: tuple[int, int, str]) -> Exception:
        from drive_hil.records import RecordError

        _err, which, text = payload
        rec = self.node.rec
        path = rec.frames_path if which == 0 else rec.trace_path
        return RecordError(f"cannot write {path}: {text}")

    # -- events
    def _frame(self, frame: tuple[float, int, bytes, int]) -> None:
        node = self.node
        before = node.rx.rejected
        node._classify(frame)  # never a command of this axis: the engine takes those
        grown = node.rx.rejected - before
        if grown:
            self._py_rejected += grown
            self.eng.set_rx_extra(self._py_rejected)
        if node.reset_requested:
            node.reset_requested = False
            self.eng.request_reset()

    def _raw(self, ts: float, datagram: bytes) -> None:
        from drive_hil.wire.frames import FLAG_EXTENDED
        from drive_hil.wire.mcast import unpack_frame

        link: Any = self.node.link.inner
        frame = unpack_frame(datagram, ts)
        if frame is None:
            link.bad_datagrams += 1
            return
        ids = link._ids
        if ids is not None and (frame[1] not in ids or frame[3] & FLAG_EXTENDED):
            return
        if frame[1] == self.node.cmd_id and not frame[3] & self.node.foreign:
            self.eng.feed(ts, frame[2])  # a command laid out otherwise: the engine takes it
            return
        self._frame(frame)

    def _safe(self, why: int, value: float) -> None:
        node = self.node
        self._pull()
        t = node.sim_time
        if why == _compiled.SAFE_WATCHDOG:
            w = node.sc.run.watchdog_periods
            evidence = node.evidence()
            node._enter_safe(t, node.F.COMMAND_TIMEOUT, f"no valid command for {w} periods"
                             + (f" ({evidence})" if evidence else ""))
        elif why == _compiled.SAFE_PEER_LOST:
            p = node.sc.run.peer_timeout_s
            node._enter_safe(t, node.F.PEER_LOST, f"the controller was silent for {p:g} s "
                             "(no frame at all)")
        elif why == _compiled.SAFE_INVALID:
            evidence = node.evidence()
            node._enter_safe(t, node.F.COMMAND_INVALID, f"no valid command answering sample "
                             f"{round(t / node.dt)} in {int(value)} offers"
                             + (f" ({evidence})" if evidence else ""))
        elif why == _compiled.SAFE_OVERCURRENT:
            node._enter_safe(t, node.F.OVERCURRENT,
                             f"phase current {value:.1f} A above {node.i_max:.1f} A")
        else:
            from drive_hil.units import RPM

            node._enter_safe(t, node.F.OVERSPEED,
                             f"speed {value / RPM:.0f} rpm above {node.w_max / RPM:.0f} rpm")

    # -- counters
    def _pull(self, final: bool = False) -> None:
        """The engine's counters into the node's (the node's own stay the node's)."""
        node, st = self.node, self.eng.stats()
        x, _, sim_time = self.eng.state()
        node.sim_time = sim_time
        node.last_cmd_t = st["last_cmd_t"]
        for k in _COUNTS:
            node.counts[k] = self._base[k] + st[k]
        node.commands_lost = self._lost_base + st["commands_lost"]
        node.rx_total += st["rx_total"] - self._rx_seen
        self._rx_seen = st["rx_total"]
        for reason, n in st["reasons"].items():
            grown = n - self._reasons[reason]
            if grown:
                setattr(node.rx, reason, getattr(node.rx, reason) + grown)
                self._reasons[reason] = n
        for reason, ns in st["first_reject_ns"].items():
            node.first_reject.setdefault(reason, (ns - node.wall0) * 1e-9)
        node.tick_misses = st["tick_misses"]
        node.overrun.update(events=st["overrun_events"], periods=st["overrun_periods"],
                            worst_ns=st["worst_overrun_ns"])
        if not final:
            return
        node.final_state = x
        node.cycle = node.rec.rows_recorded()  # the periods recorded
        node.tx += st["tx"]
        p = node.proto
        enc, cur, status, timing, missed_on_wire = self.eng.counters()
        if p.fd:
            node.counters[p.SENSOR] = enc
        else:
            node.counters[p.ENCODER], node.counters[p.CURRENTS] = enc, cur
        node.counters[p.STATUS], node.counters[p.TIMING] = status, timing
        node.missed_on_wire = missed_on_wire
        node.record_waits = st["record_waits"]
        node.counts["reoffers"] += st["reoffers"]
        node.counts["would_miss"] += st["would_miss"]
        if node.sc.run.mode == "realtime":  # the misses that never came, not even late
            node.commands_lost = max(0, node.counts["misses"] - node.counts["late"])
        rx = node.e2e[p.COMMAND]
        *statuses, lost, last, candidate = st["e2e"]
        for status, n in zip(E2EStatus, statuses, strict=True):
            rx.counts[status] += n
        rx.lost += lost
        rx.last_counter = None if last < 0 else last
        rx.candidate = None if candidate < 0 else candidate
        latency, lateness = self.eng.durations()
        _merge(node.latency, latency)
        _merge(node.lateness, lateness)
        mon, m = node.cmd_monitor, st["monitor"]
        mon.count += m["frames"]
        mon.early += m["early"]
        mon.late += m["late"]
        mon.timeouts += m["timeouts"]
        mon.no_new_data += m["no_new_data"]
        inner = node.link
        if hasattr(inner, "own_echoes"):
            inner.own_echoes += st["own_echoes"]
        if hasattr(inner, "bad_frames"):
            inner.bad_frames += st["bad_frames"]


def _merge(d: Durations, c: tuple[int, int, list[int]]) -> None:
    count, mx, counts = c
    d.count += count
    d.max = max(d.max, mx)
    d.counts = [a + b for a, b in zip(d.counts, counts, strict=True)]


# ----------------------------------------------------------------------------- floors


def timer_floor(rate_hz: float, seconds: float, fifo: bool = False) -> dict[str, Any]:
    """This host's timer floor at ``rate_hz``: a bare absolute-deadline sleep loop (in C
    where the engine is built, else in Python), late ticks and the worst lateness."""
    n = max(1, round(rate_hz * seconds))
    if _compiled is not None:
        late, worst, on = _compiled.timer_floor(rate_hz, n, fifo)
        how = "compiled"
    else:
        late, worst, on = _python_timer_floor(rate_hz, n), 0, False
        how = "python"
        late, worst = late
    return {"rate_hz": rate_hz, "ticks": n, "late": int(late), "late_rate": late / n,
            "worst_late_us": round(worst * 1e-3, 1), "sched_fifo": bool(on), "loop": how}


def _python_timer_floor(rate_hz: float, n: int,
                        work: Callable[[], object] | None = None) -> tuple[int, int]:
    """Ticks of a Python absolute-deadline loop woken more than a period late, and the worst
    lateness [ns]; ``work()`` (if given) runs in each tick, as a plant step would."""
    import select

    period = round(1e9 / rate_hz)
    late_n = worst = 0
    due = time.perf_counter_ns()
    for _ in range(n):
        due += period
        rem = due - time.perf_counter_ns()
        if rem > 0:
            select.select([], [], [], rem * 1e-9)
        late = time.perf_counter_ns() - due
        worst = max(worst, late)
        if late > period:
            late_n += 1
        if work is not None:
            work()
    return late_n, worst
