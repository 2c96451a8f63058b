"""Worst-case response times of CAN messages: the revised analysis of Davis, Burns, Bril and
Lukkien, "Controller Area Network (CAN) schedulability analysis: Refuted, revisited and
revised", Real-Time Systems 35 (2007), section 3 (eqs. 1 and 4-9), with worst-case stuffing.

For message m with transmission time C_m, period T_m, queuing jitter J_m and bit time tau:

    B_m     = max C_k over lower-priority k          (blocking, non-preemptive bus)
    t_m     = B_m + sum_{k in hep(m)} ceil((t_m + J_k) / T_k) C_k        (busy period, eq. 7)
    Q_m     = ceil((t_m + J_m) / T_m)                                     (instances, eq. 8)
    w_m(q)  = B_m + q C_m + sum_{k in hp(m)} ceil((w_m(q) + J_k + tau) / T_k) C_k   (eq. 9)
    R_m(q)  = J_m + w_m(q) - q T_m + C_m,   R_m = max_q R_m(q)           (eqs. 5-6)

A set whose utilization exceeds 1 has no finite busy period: it is reported unschedulable
without iterating. Every fixed-point iteration is also capped (``max_busy_s``), so no input can
loop forever.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

from drive_hil.analysis.bits import fd_worst_case_bits, worst_case_bits

EPS = 1e-12


@dataclass(frozen=True)
class WcrtMessage:
    name: str
    id: int
    dlc: int
    period_s: float
    jitter_s: float = 0.0
    deadline_s: float | None = None  # default: the period
    extended: bool = False
    c_s: float | None = None  # default: worst-case frame time at the bitrate
    fd: bool = False  # a CAN FD frame with bit rate switching


def frame_time_s(n_bytes: int, bitrate: float, extended: bool = False, fd: bool = False,
                 data_bitrate: float | None = None) -> float:
    """Worst-case transmission time: a classic frame at ``bitrate``, or an FD frame whose
    arbitration phase runs at ``bitrate`` and data phase (from BRS to the CRC delimiter) at
    ``data_bitrate``."""
    if not fd:
        return worst_case_bits(n_bytes, extended) / bitrate
    nominal, data = fd_worst_case_bits(n_bytes, extended)
    return nominal / bitrate + data / (data_bitrate or bitrate)


def _ceil(x: float) -> int:
    # guard against 2.0000000001 from float noise: the analysis is in exact time units
    return math.ceil(x - EPS)


def analyse(messages: list[WcrtMessage], bitrate: float,
            max_busy_s: float | None = None, data_bitrate: float | None = None
            ) -> dict[str, Any]:
    if bitrate <= 0 or (data_bitrate is not None and data_bitrate <= 0):
        raise ValueError("bitrate must be positive")
    tau = 1.0 / bitrate  # eq. 9's bit time: arbitration runs at the nominal rate
    msgs = [m if m.c_s is not None else replace(m, c_s=frame_time_s(
        m.dlc, bitrate, m.extended, m.fd, data_bitrate)) for m in messages]
    # CAN arbitration: lower identifier wins; extended ids compare by their 11-bit base first
    msgs.sort(key=lambda m: ((m.id >> 18) if m.extended else m.id, m.extended, m.id))
    util = float(sum((m.c_s or 0.0) / m.period_s for m in msgs))
    cap = max_busy_s if max_busy_s is not None else 1000.0 * max(m.period_s for m in msgs)
    out: dict[str, Any] = {"bitrate": bitrate, "data_bitrate": data_bitrate,
                           "utilization": util, "messages": {}}
    schedulable = util <= 1.0
    for i, m in enumerate(msgs):
        c = float(m.c_s)  # type: ignore[arg-type]
        deadline = m.deadline_s if m.deadline_s is not None else m.period_s
        hp, lp = msgs[:i], msgs[i + 1:]
        blocking = max((float(k.c_s) for k in lp), default=0.0)  # type: ignore[arg-type]
        r: float | None = None
        if util <= 1.0:
            r = _response(m, c, hp, blocking, tau, cap)
        ok = r is not None and r <= deadline + EPS
        schedulable = schedulable and ok
        out["messages"][m.name] = {
            "id": m.id, "dlc": m.dlc, "fd": m.fd, "period_s": m.period_s,
            "jitter_s": m.jitter_s,
            "deadline_s": deadline, "c_s": c, "blocking_s": blocking, "wcrt_s": r,
            "schedulable": ok,
        }
    out["schedulable"] = schedulable
    return out


def _response(m: WcrtMessage, c: float, hp: list[WcrtMessage], blocking: float, tau: float,
              cap: float) -> float | None:
    hep = [(k.jitter_s, k.period_s, float(k.c_s or 0.0)) for k in [*hp, m]]
    hpt = hep[:-1]
    t = blocking + c
    while True:  # busy period, eq. 7
        nxt = blocking + sum(_ceil((t + j) / per) * ck for j, per, ck in hep)
        if nxt > cap:
            return None
        if abs(nxt - t) <= EPS:
            break
        t = nxt
    q_max = _ceil((t + m.jitter_s) / m.period_s)
    worst = 0.0
    for q in range(q_max):
        w = blocking + q * c
        while True:  # queuing delay, eq. 9
            nxt = blocking + q * c + sum(_ceil((w + j + tau) / per) * ck for j, per, ck in hpt)
            if nxt > cap:
                return None
            if abs(nxt - w) <= EPS:
                break
            w = nxt
        worst = max(worst, m.jitter_s + w - q * m.period_s + c)
    return worst
