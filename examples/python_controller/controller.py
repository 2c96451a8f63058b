"""A PMSM speed controller written from the wire contract alone, as an outside engineer would:
the DBC (frames), `drive-hil describe SCENARIO --json` (the motor and the conventions) and
docs/protocol.md (answer every sample once, echo SampleSeq, E2E profile 1). It imports
nothing from drive-hil: python-can, cantools and autosar-e2e only.

    drive-hil describe pmsm_known --json > motor.json
    drive-hil dbc --scenario pmsm_known -o drive.dbc
    python controller.py --dbc drive.dbc --datasheet motor.json \\
        --interface udp_multicast --channel 239.74.163.2        # or socketcan / vcan0

Field-oriented PI control: current loops at 2000 rad/s (k_p = L w_c, k_i = R w_c) with the
rotation's voltages fed forward (the back-EMF and the cross-coupling, from the datasheet's
parameters), a speed loop at 100 rad/s, the scenario's speed and i_d setpoints (a step). It
learns the control period from EmulatorTiming before the first sample (never from a
constant) and sizes its loops from it: at long periods the current loops slow to
0.2 / period and the speed loop to a quarter of that, as a sampled PI needs. The voltage
vector is turned to the middle of the period it acts in: half a period on in lockstep, one
and a half in real time, where a command acts a period after its sample. It answers a
sample offered again with the same voltages (the lockstep rule), and stops on FINISHED or
SAFE_STATE.
"""

from __future__ import annotations

import argparse
import json
import math
import sys

import can
import cantools
from e2e.p01 import e2e_p01_check, e2e_p01_protect


def pi(kp: float, ki: float, lim: float):  # a PI with a clamped integrator
    state = {"i": 0.0}

    def step(err: float, dt: float) -> float:
        state["i"] = max(-lim, min(lim, state["i"] + ki * err * dt))
        return max(-lim, min(lim, kp * err + state["i"]))
    return step


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--dbc", required=True)
    ap.add_argument("--datasheet", required=True, help="drive-hil describe ... --json")
    ap.add_argument("--interface", default="socketcan")
    ap.add_argument("--channel", default="vcan0")
    args = ap.parse_args()

    with open(args.datasheet) as f:
        sheet = json.load(f)
    m = {p["name"]: p["value"] for p in sheet["motor"]["parameters"]}
    v_max = sheet["inverter"]["v_dc_v"] / math.sqrt(3.0)  # linear modulation limit
    axis = sheet["wire"]["axis"]
    db = cantools.database.load_file(args.dbc)
    msg = {x.name: x for x in db.messages}
    sample_id = msg["EncoderSample"].frame_id + axis
    currents_id = msg["PhaseCurrents"].frame_id + axis
    status_id = msg["EmulatorStatus"].frame_id + axis
    timing_id = msg["EmulatorTiming"].frame_id + axis
    command = msg["VoltageCommand"]
    command_id = command.frame_id + axis
    states = {int(k): str(v) for k, v in msg["EmulatorStatus"]
              .get_signal_by_name("DriveState").choices.items()}

    k_t = 1.5 * m["n_p"] * m["psi_m"]  # torque constant of the amplitude-invariant transform
    # a command acts at once in lockstep, a period after its sample in real time
    advance = 1.5 if sheet["timing"]["mode"] == "realtime" else 0.5
    loops = None  # the PIs, sized once the control period is known

    def make_loops(dt: float):
        w_c = min(2000.0, 0.2 / dt)  # current loops: w_c dt <= 0.2
        w_s = min(100.0, w_c / 4.0)  # the speed loop well inside them
        return (pi(m["l_d"] * w_c, m["r_s"] * w_c, v_max),
                pi(m["l_q"] * w_c, m["r_s"] * w_c, v_max),
                pi(m["j"] * w_s / k_t * 2.0, m["j"] * w_s ** 2 / k_t, 10.0))
    ref = sheet["reference"]  # the scenario's setpoints (a step here)
    w_ref = ref["speed_rpm"] * 2 * math.pi / 60
    i_d_ref = ref["i_d_a"]
    half_count = sheet["sensors"]["angle_resolution_rad"] / 2  # the encoder truncates

    bus = can.Bus(interface=args.interface, channel=args.channel)
    counter, dt, pending, last = 0, None, None, None
    try:
        while True:
            frame = bus.recv(10.0)
            if frame is None:
                return 1  # the emulator went silent
            fid, data = frame.arbitration_id, bytearray(frame.data)
            if fid in (sample_id, currents_id, status_id, timing_id) and not e2e_p01_check(
                    data, fid, length=len(data)):
                continue  # a wrong CRC: never act on it
            if fid == timing_id:
                dt = db.decode_message(fid - axis, bytes(data))["ControlPeriod"]
                if loops is None:
                    loops = make_loops(dt)
            elif fid == status_id:
                state = states.get(int(db.decode_message(fid - axis, bytes(data),
                                                         decode_choices=False)["DriveState"]))
                if state in ("FINISHED", "SAFE_STATE"):
                    return 0
            elif fid == sample_id:
                pending = db.decode_message(fid - axis, bytes(data))
            elif fid == currents_id and pending is not None and loops is not None:
                cur = db.decode_message(fid - axis, bytes(data))
                seq = int(pending["SampleSeq"])
                if int(cur["SampleSeqLow"]) != seq % 16:
                    continue
                if last is not None and last[0] == seq:
                    volts = last[1]  # the same sample offered again: the same answer
                else:
                    th = m["n_p"] * (pending["RotorAngle"] + half_count)
                    ia, ib, ic = cur["Current_a"], cur["Current_b"], cur["Current_c"]
                    al, be = (2 * ia - ib - ic) / 3, (ib - ic) / math.sqrt(3)
                    i_d = al * math.cos(th) + be * math.sin(th)
                    i_q = -al * math.sin(th) + be * math.cos(th)
                    pi_d, pi_q, pi_w = loops
                    i_q_ref = pi_w(w_ref - pending["RotorSpeed"], dt)
                    w_e = m["n_p"] * pending["RotorSpeed"]
                    u_d = pi_d(i_d_ref - i_d, dt) - w_e * m["l_q"] * i_q
                    u_q = pi_q(i_q_ref - i_q, dt) + w_e * (m["l_d"] * i_d + m["psi_m"])
                    th += m["n_p"] * pending["RotorSpeed"] * advance * dt
                    ua = u_d * math.cos(th) - u_q * math.sin(th)
                    ub_ = u_d * math.sin(th) + u_q * math.cos(th)
                    volts = (ua, -ua / 2 + ub_ * math.sqrt(3) / 2,
                             -ua / 2 - ub_ * math.sqrt(3) / 2)
                last = (seq, volts)
                lim = command.get_signal_by_name("Voltage_a").maximum
                out = bytearray(command.encode({
                    "E2E_CRC": 0, "E2E_Counter": counter, "AnswersSeq": seq,
                    "Voltage_a": max(-lim, min(lim, volts[0])),
                    "Voltage_b": max(-lim, min(lim, volts[1])),
                    "Voltage_c": max(-lim, min(lim, volts[2])), "OutputEnable": 1}))
                e2e_p01_protect(out, command_id, length=len(out), increment_counter=False)
                bus.send(can.Message(arbitration_id=command_id, data=out,
                                     is_extended_id=False))
                counter = (counter + 1) % 15
                pending = None
    finally:
        bus.shutdown()


if __name__ == "__main__":
    sys.exit(main())
