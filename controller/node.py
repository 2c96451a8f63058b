"""The controller node: reads sensor frames, runs the control law, answers with commands.

For each sample k it needs EncoderSample k and PhaseCurrents k (paired by SampleSeqLow), both
passing their E2E checks; it answers with one VoltageCommand echoing k. A sample it cannot
complete (a sensor frame lost or failing E2E) gets a safe answer instead, OutputEnable = 0,
once the sample is known to be incomplete (the next sample starts, or in real time half a
period passes), so neither side waits on it. In lockstep nothing here depends on wall time.
It stops when the
emulator reports FINISHED (or, in lockstep, SAFE_STATE), or when the emulator stays silent
for ``run.peer_timeout_s``: every wait is bounded.

In real time it also checks the sensor frames' cycle times (CANoe-style) and its own compute
time against ``controller.compute_budget_s``, and can ask the emulator to leave its safe state
(``controller.reset_after_s``).
"""

from __future__ import annotations

import gc
import math
import time
from dataclasses import dataclass, field
from typing import Any

import can

from controller.laws.pmsm_iol import IolGains, PmsmIolLaw
from controller.laws.pmsm_mras import (
    FluxResistanceEstimator,
    MrasGains,
    MrasLoadEstimator,
    ObserverGains,
    error_matrix,
)
from controller.laws.srm import SrmControl, SrmGains, SrmModel
from controller.laws.srm_adaptive import AdaptiveGains, SrmAdaptive
from controller.references import SpeedReference
from drive_hil.faults import WireFaults, register_ids
from drive_hil.scenario import Scenario
from drive_hil.timing import Clock, CycleMonitor, MonotonicClock, percentiles_us
from drive_hil.wire.bus import set_receive_filters
from drive_hil.wire.e2e import COUNTER_MODULO, E2EReceiver, E2EStatus
from drive_hil.wire.protocol import Protocol, seq_delta
from drive_hil.wire.transforms import abc_to_dq, dq_to_abc

FINISHED, SAFE_STATE = 3, 2
#: adaptation gains per SRM update law (relative rates, measured in docs/srm.md)
DEFAULT_GAIN = {"lyapunov": 1e-6, "gradient": 2.0, "normalized_gradient": 1e4,
                "least_squares": 1e5, "ls_forgetting": 1e5}
RESET_FAULT = 1


@dataclass
class ControllerResult:
    exit_reason: str
    samples: int
    commands_sent: int
    rx: int
    incomplete_samples: int
    safe_answers: int
    rx_rejected: dict[str, int]
    e2e: dict[str, dict[str, int]]
    compute_ns: list[int] = field(repr=False)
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

    def summary(self) -> dict[str, Any]:
        return {
            "exit_reason": self.exit_reason,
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
            "emulator_state": self.emulator_state,
            "emulator_fault": self.emulator_fault,
        }


class ControllerNode:
    def __init__(self, scenario: Scenario, bus: can.BusABC, clock: Clock | None = None) -> None:
        self.sc = scenario
        self.bus = bus
        self.clock = clock or MonotonicClock()
        self.proto = Protocol(scenario.run.axis)
        if scenario.run.receive_filters:  # as early as the node knows its IDs
            set_receive_filters(bus, self.proto.controller_rx_ids())
        self.model = scenario.controller_model()
        c = scenario.controller
        self.dt = scenario.run.control_period_s
        self.realtime = scenario.run.mode == "realtime"
        self.law = PmsmIolLaw(
            self.model,
            IolGains(k_w1=c.k_w1, k_w2=c.k_w2, k_w0=c.k_w0, k_id=c.k_id, k_id0=c.k_id0),
            v_max=scenario.plant.v_dc / math.sqrt(3.0),
            dt=self.dt,
        )
        self.reference = SpeedReference(scenario.reference)
        self.srm: SrmControl | SrmAdaptive | None = None
        if scenario.motor.kind == "srm":
            # seed 000: the controller knows the fundamental of the inductance (section 3.2),
            # off by controller.model_error where the adaptive laws are to find it
            true_model = SrmModel.of(scenario.srm_params())
            e = c.model_error
            model = SrmModel(true_model.n_r, true_model.r * (1 + e), true_model.c0 * (1 - e),
                             true_model.c1 * (1 - e / 2), true_model.j * (1 + e),
                             true_model.b * (1 + e))
            if c.update_law == "known":
                self.srm = SrmControl(model, SrmGains(c.k_i, c.lambda_p, c.lambda_w, c.i_max),
                                      c.commutator, c.overlap_deg, v_max=scenario.plant.v_dc,
                                      dt=self.dt)
            else:
                gain = c.adapt_gain if c.adapt_gain is not None else DEFAULT_GAIN[c.update_law]
                self.srm = SrmAdaptive(
                    model, c.update_law,
                    AdaptiveGains(k_a=c.lambda_p + c.lambda_w, k_w=c.lambda_p * c.lambda_w,
                                  k_e0=c.k_e0, gamma=gain, forgetting=c.forgetting, k_i=c.k_i,
                                  i_max=c.i_max),
                    c.commutator, c.overlap_deg, v_max=scenario.plant.v_dc, dt=self.dt)
        advance = c.angle_advance_periods
        if advance is None:
            advance = 1.5 if self.realtime else 0.5
        self.advance = advance * self.dt
        # the encoder truncates to its last full count: the best angle estimate is mid-count
        self.angle_offset = 0.5 * self.proto.encoder.message.get_signal_by_name("RotorAngle").scale
        self.budget_ns = round((c.compute_budget_s or 0.5 * self.dt) * 1e9)
        # real time only: lockstep must not depend on host speed, so there a sample waits
        # for its frames (the emulator's own bounded wait handles a frame that never comes)
        self.sample_timeout = min(0.005, 0.5 * self.dt) if self.realtime else None
        est = c.estimate
        self.r0 = est.r_s0 if est.r_s0 is not None else self.model.r_s
        self.psi0 = est.psi_m0 if est.psi_m0 is not None else self.model.psi_m
        self.load_est = (
            MrasLoadEstimator(error_matrix(c.k_w1, c.k_w2, c.k_id), self.model.n_p,
                              self.model.j, MrasGains(est.k_tp, est.k_ti), est.t_load0)
            if est.load else None
        )
        self.flux_res = (
            FluxResistanceEstimator(self.model.l_d, self.model.l_q,
                                    ObserverGains(est.g, est.k_fp, est.k_fi, est.k_rp, est.k_ri),
                                    self.r0, self.psi0, est.flux, est.resistance)
            if est.flux or est.resistance else None
        )
        self.law.set_estimates(self.r0, self.psi0)
        self.publish_every = max(1, round(est.publish_period_s / self.dt))
        self.estimates_sent = 0
        self.resets_sent = 0
        self.sent = 0
        self._counters = dict.fromkeys(self.proto.codecs, 0)
        self._counters[Protocol.ESTIMATES] = 0
        register_ids({n: cd.frame_id for n, cd in self.proto.codecs.items()}
                     | {Protocol.ESTIMATES: self.proto.estimates.frame_id})
        self.wire = WireFaults(scenario.faults, "command", scenario.run.seed)
        self.sim_time = 0.0

    # ------------------------------------------------------------------ frames out
    def _emit(self, name: str, data: bytes) -> None:
        if self.wire.active:
            frames = self.wire.sent(name, data, self.sim_time, self.clock.wall_s())
            frames += self.wire.due(self.clock.wall_s())
        else:
            frames = [(name, data)]
        for nm, d in frames:
            f = (self.proto.estimates.frame_id if nm == Protocol.ESTIMATES
                 else self.proto.codecs[nm].frame_id)
            self.bus.send(can.Message(arbitration_id=f, data=d, is_extended_id=False))

    def _next(self, name: str) -> int:
        n = self._counters[name]
        self._counters[name] = (n + 1) % COUNTER_MODULO
        return n

    def _command(self, seq: int, u: tuple[float, float, float], enable: int) -> None:
        codec = self.proto.command
        lo, hi = codec.limits["Voltage_a"]
        ua, ub, uc = u
        data = codec.pack(self._next(Protocol.COMMAND), seq,
                          lo if ua < lo else hi if ua > hi else ua,
                          lo if ub < lo else hi if ub > hi else ub,
                          lo if uc < lo else hi if uc > hi else uc, enable)
        self._emit(Protocol.COMMAND, bytes(data))
        self.sent += 1

    def _publish_estimates(self, r_s: float, psi_m: float, t_load: float) -> None:
        if not math.isfinite(r_s + psi_m + t_load):
            return
        codec = self.proto.estimates
        lim = codec.limits
        values = {
            "R_s_hat": min(max(r_s, lim["R_s_hat"][0]), lim["R_s_hat"][1]),
            "Psi_m_hat": min(max(psi_m, lim["Psi_m_hat"][0]), lim["Psi_m_hat"][1]),
            "T_L_hat": min(max(t_load, lim["T_L_hat"][0]), lim["T_L_hat"][1]),
        }
        self._emit(Protocol.ESTIMATES, bytes(codec.pack(self._next(Protocol.ESTIMATES), 0,
                                                        values)))
        self.estimates_sent += 1

    def _publish_srm(self, est: dict[str, float]) -> None:
        codec = self.proto.estimates
        lim = codec.limits

        def fit(name: str, v: float) -> float:
            lo, hi = lim[name]
            return min(max(v, lo), hi) if math.isfinite(v) else lo

        for mux, values in ((1, {"R_hat": est["r"], "C0_hat": est["c0"], "C1_hat": est["c1"]}),
                            (2, {"J_hat": est["J"], "B_hat": est["B"]})):
            data = codec.pack(self._next(Protocol.ESTIMATES), mux,
                              {k: fit(k, v) for k, v in values.items()})
            self._emit(Protocol.ESTIMATES, bytes(data))
            self.estimates_sent += 1

    def _safe_answer(self, seq: int, answered: int | None) -> int:
        """Answer sample ``seq`` with the outputs off, once; returns the sample answered."""
        if answered != seq:
            self._command(seq, (0.0, 0.0, 0.0), 0)
            self.safe_answers += 1
        return seq

    def _request_reset(self) -> None:
        data = self.proto.request.pack(self._next(Protocol.REQUEST), RESET_FAULT)
        self._emit(Protocol.REQUEST, bytes(data))
        self.resets_sent += 1

    # ------------------------------------------------------------------ the loop
    def run(self) -> ControllerResult:
        proto, bus, clock, law, sc = self.proto, self.bus, self.clock, self.law, self.sc
        n_p = self.model.n_p
        enc_id, cur_id, st_id = (proto.encoder.frame_id, proto.currents.frame_id,
                                 proto.status.frame_id)
        own_ids = {proto.command.frame_id, proto.estimates.frame_id, proto.request.frame_id}
        load_est, flux_res = self.load_est, self.flux_res
        srm = self.srm
        t_load_hat = load_est.value if load_est else 0.0
        dt_load_hat = 0.0
        r_hat, psi_hat = self.r0, self.psi0
        dt = self.dt
        publish_every = self.publish_every
        estimating = load_est is not None or flux_res is not None
        other = proto.all_axes_ids() - set(proto.by_id)
        e2e = {name: E2EReceiver(max_delta_counter=3) for name in
               (proto.ENCODER, proto.CURRENTS, proto.STATUS)}
        tm = sc.timing
        monitors = {name: CycleMonitor(cyc, tm.rel_tolerance, tm.abs_min_s, tm.abs_max_s,
                                       tm.timeout_cycles)
                    for name, cyc in ((proto.ENCODER, dt), (proto.CURRENTS, dt),
                                      (proto.STATUS, sc.run.status_period_s))}
        rejected = {"unknown_id": 0, "other_axis": 0, "wrong_length": 0, "wrong_crc": 0,
                    "out_of_range": 0, "e2e_sequence": 0, "error_or_remote": 0}
        checks = {enc_id: (proto.encoder.check, proto.ENCODER),
                  cur_id: (proto.currents.check, proto.CURRENTS),
                  st_id: (proto.status.check, proto.STATUS)}
        i_d_ref = sc.reference.i_d_a
        peer_timeout = sc.run.peer_timeout_s
        realtime = self.realtime
        budget = self.budget_ns
        reset_after = sc.controller.reset_after_s
        pending: tuple[float, ...] | None = None
        pending_since = 0.0
        last_seq: int | None = None
        answered: int | None = None
        k = 0
        compute: list[int] = []
        overruns = rx = samples = incomplete = nonfinite = silences = 0
        self.safe_answers = 0
        safe_on_silence = False
        # real time: no sensor frame for timeout_cycles periods is a silence
        sensor_silence = sc.timing.timeout_cycles * dt
        silence_timeout = min(peer_timeout, sensor_silence) if realtime else peer_timeout
        emu_state: int | None = None
        emu_fault: int | None = None
        safe_seen_at: float | None = None
        exit_reason = "peer_lost"
        cpu0 = time.process_time()
        last_heard = time.monotonic()
        law.reset()
        gc_was = gc.isenabled()
        if realtime:
            gc.disable()  # no reference cycles here; no collector pauses mid-run
        zero = (0.0, 0.0, 0.0)
        try:
            while True:
                timeout = (self.sample_timeout if pending is not None and self.sample_timeout
                           else silence_timeout)
                msg = bus.recv(timeout=timeout)
                now = time.monotonic()
                if msg is None:
                    if (pending is not None and self.sample_timeout is not None
                            and now - pending_since >= self.sample_timeout):
                        # the currents of the pending sample never came: answer it safely
                        answered = self._safe_answer(int(pending[2]), answered)
                        incomplete += 1
                        pending = None
                        continue
                    if now - last_heard >= peer_timeout:
                        exit_reason = "peer_lost"
                        break
                    if realtime and not safe_on_silence and last_seq is not None \
                            and now - last_heard >= sensor_silence:
                        # the sensor frames stopped: switch the outputs off (answering the
                        # sample that would have come next), once per silence
                        self._command((last_seq + 1) % 4096, zero, 0)
                        safe_on_silence = True
                        silences += 1
                    continue
                fid = msg.arbitration_id
                if fid in own_ids:
                    continue  # our own frames looped back (udp_multicast)
                rx += 1
                if msg.is_error_frame or msg.is_remote_frame:
                    rejected["error_or_remote"] += 1
                    continue
                entry = checks.get(fid)
                if entry is None or msg.is_extended_id:
                    rejected["other_axis" if fid in other else "unknown_id"] += 1
                    continue
                last_heard = now
                safe_on_silence = False
                check, name = entry
                if realtime:
                    monitors[name].frame(msg.timestamp)
                reason, values = check(msg.data)
                if values is None:
                    rejected[reason] += 1
                    if reason == "wrong_crc":
                        e2e[name].check(0, False)
                    values = None
                else:
                    status = e2e[name].check(int(values[1]), True)
                    if status is E2EStatus.REPEATED or status is E2EStatus.WRONGSEQUENCE:
                        rejected["e2e_sequence"] += 1
                        values = None
                if fid == st_id:
                    if values is None:
                        continue
                    emu_state, emu_fault = int(values[2]), int(values[3])
                    if emu_state == FINISHED:
                        exit_reason = "finished"
                        break
                    if emu_state == SAFE_STATE:
                        if not realtime:
                            exit_reason = "emulator_safe_state"
                            break
                        if safe_seen_at is None:
                            safe_seen_at = now
                        if reset_after is not None and now - safe_seen_at >= reset_after:
                            self._request_reset()
                            safe_seen_at = now  # ask again later if it stays
                    else:
                        safe_seen_at = None
                    continue
                if fid == enc_id:
                    if values is None:
                        continue  # rejected (corrupt, repeated, out of sequence): keep waiting
                    if pending is not None:  # its currents never came
                        answered = self._safe_answer(int(pending[2]), answered)
                        incomplete += 1
                    pending = values
                    pending_since = now
                    continue
                # PhaseCurrents
                if values is None and pending is None:
                    continue  # a rejected copy of a sample already answered, or noise
                if values is None or pending is None or (int(pending[2]) & 0xF) != int(values[2]):
                    # this sample cannot be completed: answer it safely if we know which it is
                    if pending is not None:
                        seq = int(pending[2])
                    elif values is not None and last_seq is not None and \
                            ((last_seq + 1) & 0xF) == int(values[2]):
                        seq = (last_seq + 1) % 4096
                    else:
                        seq = -1
                    if seq >= 0 and answered != seq:
                        answered = self._safe_answer(seq, answered)
                        last_seq = seq
                    incomplete += 1
                    pending = None
                    continue
                t0 = clock.now_ns()
                seq = int(pending[2])
                k = seq if last_seq is None else k + seq_delta(seq, last_seq)
                last_seq = seq
                self.sim_time = k * dt
                if srm is not None:
                    theta_m = pending[3] + self.angle_offset + pending[4] * self.advance
                    pending_w = pending[4]
                    pending = None
                    u = srm.update(theta_m, pending_w, (values[3], values[4], values[5]),
                                   self.reference(k * dt))
                    if math.isfinite(u[0] + u[1] + u[2]):
                        self._command(seq, u, 1)
                    else:
                        self._command(seq, zero, 0)
                        nonfinite += 1
                        srm.reset()
                    answered = seq
                    if isinstance(srm, SrmAdaptive) and k % publish_every == 0:
                        self._publish_srm(srm.estimates)
                    compute.append(clock.now_ns() - t0)
                    samples += 1
                    continue
                theta_e = n_p * (pending[3] + self.angle_offset)
                omega_e = n_p * pending[4]
                pending = None
                i_d, i_q = abc_to_dq(values[3], values[4], values[5], theta_e)
                w, dw, ddw = self.reference(k * dt)
                v_d, v_q = law.update(omega_e, i_d, i_q, (n_p * w, n_p * dw, n_p * ddw), i_d_ref,
                                      t_load_hat, dt_load_hat)
                if estimating:
                    if load_est is not None:
                        t_load_hat = load_est.update(*law.model_error, dt)
                        dt_load_hat = load_est.rate
                    if flux_res is not None:
                        r_hat, psi_hat = flux_res.update(i_q, i_d, v_q, v_d, omega_e, dt)
                        law.set_estimates(r_hat, psi_hat)
                u = dq_to_abc(v_d, v_q, theta_e + omega_e * self.advance)
                if math.isfinite(u[0] + u[1] + u[2]):
                    self._command(seq, u, 1)
                else:  # never a silent wrong command: switch the outputs off, count it, go on
                    self._command(seq, zero, 0)
                    nonfinite += 1
                    law.reset()
                answered = seq
                spent = clock.now_ns() - t0
                compute.append(spent)
                if spent > budget:
                    overruns += 1
                samples += 1
                if estimating and k % publish_every == 0:
                    self._publish_estimates(r_hat, psi_hat, t_load_hat)
        finally:
            if gc_was:
                gc.enable()
        timing = {n: m.summary() for n, m in monitors.items()} if realtime else {}
        if realtime:  # a cycle without a frame is AUTOSAR's NONEWDATA, counted per message
            for n, mon in monitors.items():
                e2e[n].counts[E2EStatus.NONEWDATA] += mon.no_new_data
        return ControllerResult(
            exit_reason=exit_reason, samples=samples, commands_sent=self.sent, rx=rx,
            incomplete_samples=incomplete, safe_answers=self.safe_answers, rx_rejected=rejected,
            e2e={n: r.summary() | {"lost": r.lost} for n, r in e2e.items()},
            compute_ns=compute, compute_overruns=overruns if realtime else 0,
            emulator_state=emu_state, emulator_fault=emu_fault,
            estimates_sent=self.estimates_sent, resets_sent=self.resets_sent, timing=timing,
            faults_injected=dict(self.wire.injected), cpu_s=time.process_time() - cpu0,
            nonfinite_outputs=nonfinite, safe_outputs_on_silence=silences,
            estimator_resets=(load_est.diverged if load_est else 0)
            + (flux_res.diverged if flux_res else 0),
        )
