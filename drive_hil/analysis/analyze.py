"""``drive-hil analyze``: measured timing of a CAN log against the DBC, vectorized.

Per message: count, cycle-time statistics against the DBC's cycle time, violations (an
interval outside (1 +- tolerance) x cycle), gaps (an interval above 2 x cycle), the AUTOSAR E2E
states of every protected frame (CRC checked with a vectorized CRC-8 SAE J1850, counters
classified as in :mod:`drive_hil.wire.e2e`), decoded-signal
ranges. Latency: each VoltageCommand paired with
the PhaseCurrents frame of the sample it answers (by sequence number, per axis). Bus load:
exact frame lengths (:mod:`drive_hil.analysis.bits`) per 100 ms window and overall, beside the
nominal and worst-case figures.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from drive_hil.analysis import bits as B
from drive_hil.analysis.logs import FrameArrays
from drive_hil.wire.protocol import AXIS_MASK, cycle_time_s

# CRC-8 SAE J1850 (poly 0x1D) table, as AUTOSAR Crc_CalculateCRC8
_TABLE = np.zeros(256, dtype=np.uint8)
for _i in range(256):
    _c = _i
    for _ in range(8):
        _c = ((_c << 1) ^ 0x1D) & 0xFF if _c & 0x80 else (_c << 1) & 0xFF
    _TABLE[_i] = _c


def e2e_p01_crc(data: np.ndarray, data_id: np.ndarray) -> np.ndarray:
    """Profile-1 CRC (data-id mode BOTH) of rows of 8-byte payloads, byte 0 excluded.

    AUTOSAR profile 1 chains Crc_CalculateCRC8 so that the effective register starts at 0x00
    with no final XOR; data-id low byte, high byte, then payload bytes 1..7
    (tests/test_analyze.py checks this against autosar-e2e)."""
    crc = np.zeros(data.shape[0], dtype=np.uint8)
    for col in (data_id & 0xFF, (data_id >> 8) & 0xFF):
        crc = _TABLE[crc ^ col.astype(np.uint8)]
    for j in range(1, data.shape[1]):
        crc = _TABLE[crc ^ data[:, j]]
    return crc


def _words(rows: np.ndarray) -> np.ndarray:
    """(N, n) payload bytes as (N, ceil(n/8)) little-endian 64-bit words (FD payloads too)."""
    n = rows.shape[1]
    padded = np.zeros((rows.shape[0], -(-n // 8) * 8), dtype=np.uint8)
    padded[:, :n] = rows
    return padded.view("<u8")


def _signal_values(words: np.ndarray, sig: Any) -> np.ndarray:
    w, s = divmod(sig.start, 64)
    v = words[:, w] >> np.uint64(s)
    if s + sig.length > 64:  # the signal spans two words
        v = v | (words[:, w + 1] << np.uint64(64 - s))
    v = v & np.uint64((1 << sig.length) - 1)
    iv = v.astype(np.int64)
    if sig.is_signed:
        iv = np.where(iv >= (1 << (sig.length - 1)), iv - (1 << sig.length), iv)
    return iv * float(sig.scale) + float(sig.offset)


def _stats(x: np.ndarray) -> dict[str, float | None]:
    if x.size == 0:
        return {k: None for k in ("mean", "std", "min", "max", "p50", "p99")}
    p50, p99 = np.percentile(x, [50, 99])
    return {"mean": float(x.mean()), "std": float(x.std()), "min": float(x.min()),
            "max": float(x.max()), "p50": float(p50), "p99": float(p99)}


def _e2e_states(counter: np.ndarray, crc_good: np.ndarray, max_delta: int = 3) -> dict[str, int]:
    """E2E classification of one message stream, exactly as the receivers do
    (:class:`drive_hil.wire.e2e.E2EReceiver`, whose state depends on the history: a compiled
    loop over small ints, fast enough for millions of frames)."""
    from drive_hil.wire.e2e import E2EReceiver

    rx = E2EReceiver(max_delta)
    check = rx.check
    for c, ok in zip(counter.tolist(), crc_good.tolist(), strict=True):
        check(c, ok)
    out: dict[str, int] = {k: v for k, v in rx.summary().items() if k != "NONEWDATA"}
    out["lost"] = rx.lost
    return out


def message_key(name: str, axis: int) -> str:
    return name if axis == 0 else f"{name}/axis{axis}"


def run_mode(ids: np.ndarray, data: np.ndarray, dlc: np.ndarray, db: Any) -> tuple[str | None,
                                                                                  str]:
    """The run mode the log's EmulatorTiming frames announce, and the clock its timestamps are
    on: a lockstep log is on simulated time (drive-hil records it so), a real-time one on the
    kernel's receive stamps. (None, "wall") for a log without EmulatorTiming."""
    try:
        msg = db.get_message_by_name("EmulatorTiming")
    except KeyError:
        return None, "wall"
    sel = np.nonzero((ids & ~0x7) == msg.frame_id)[0]
    for i in sel[:8]:
        try:
            mode = msg.decode(bytes(data[i, :dlc[i]]), decode_choices=True)["RunMode"]
        except Exception:  # a spoiled frame: the next one tells
            continue
        name = str(mode).lower()
        return name, "simulated" if name == "lockstep" else "wall"
    return None, "wall"


def analyze(fr: FrameArrays, db: Any, bitrate: float, data_bitrate: float | None = None,
            cycle_tolerance: float = 0.5, deadline_s: float | None = None,
            cycle_override_s: float | None = None) -> dict[str, Any]:
    n = len(fr)
    res: dict[str, Any] = {"frames": n, "bitrate": bitrate, "data_bitrate": data_bitrate}
    if n == 0:
        res.update(duration_s=0.0, bus_load={"exact": None, "nominal": None,
                                             "worst_case": None},
                   messages={}, latency_us={"p50": None, "p99": None, "max": None},
                   deadline_misses=0, duplicate_answers=0, unknown_ids={})
        return res
    order = np.argsort(fr.t, kind="stable")
    t = fr.t[order]
    ids, data, dlc = fr.id[order], fr.data[order], fr.dlc[order]
    ext, fd, brs, special = fr.extended[order], fr.fd[order], fr.brs[order], fr.special[order]
    res["duration_s"] = float(t[-1] - t[0])
    res["run_mode"], res["clock"] = run_mode(ids, data, dlc, db)
    valid = ~special
    times = _frame_times(ids, data, dlc, ext, fd, brs, valid, bitrate, data_bitrate)
    _bus_load(res, t, times, bitrate, bool(fd.any()))
    streams = _messages(res, db, t, ids, data, dlc, ext, valid, cycle_tolerance,
                        cycle_override_s)
    res["error_or_remote_frames"] = int(special.sum())
    _latency_section(res, db, t, data, streams, deadline_s, cycle_override_s)
    return res


def _frame_times(ids: np.ndarray, data: np.ndarray, dlc: np.ndarray, ext: np.ndarray,
                 fd: np.ndarray, brs: np.ndarray, valid: np.ndarray, bitrate: float,
                 data_bitrate: float | None) -> dict[str, np.ndarray]:
    """Each frame's time on the bus: exact (its own stuff bits), nominal, worst case."""
    n = ids.size
    nominal_bits = np.zeros(n, dtype=np.float64)
    exact_time = np.zeros(n, dtype=np.float64)
    nominal_time = np.zeros(n, dtype=np.float64)
    worst_time = np.zeros(n, dtype=np.float64)
    fast_rate = data_bitrate or bitrate
    for is_ext in (False, True):
        for is_fd in (False, True):
            for size in np.unique(dlc[valid & (ext == is_ext) & (fd == is_fd)]):
                sel = np.nonzero(valid & (ext == is_ext) & (fd == is_fd) & (dlc == size))[0]
                rows = data[sel, :size]
                slow, fast = B.frame_bits(ids[sel], rows, extended=is_ext, fd=is_fd,
                                          brs=brs[sel] if is_fd else None)
                exact_time[sel] = slow / bitrate + fast / fast_rate
                if is_fd:
                    a, d = B.fd_nominal_bits(int(size), is_ext)
                    wa, wd = B.fd_worst_case_bits(int(size), is_ext)
                    nominal_time[sel] = a / bitrate + d / fast_rate
                    worst_time[sel] = wa / bitrate + wd / fast_rate
                    nominal_bits[sel] = a + d
                else:
                    nominal_time[sel] = B.nominal_bits(int(size), is_ext) / bitrate
                    worst_time[sel] = B.worst_case_bits(int(size), is_ext) / bitrate
                    nominal_bits[sel] = B.nominal_bits(int(size), is_ext)
    return {"exact": exact_time, "nominal": nominal_time, "worst": worst_time,
            "nominal_bits": nominal_bits}


def _bus_load(res: dict[str, Any], t: np.ndarray, times: dict[str, np.ndarray],
              bitrate: float, any_fd: bool) -> None:
    """res["bus_load"] and the 100 ms windows."""
    duration = res["duration_s"]
    exact_time = times["exact"]

    # one frame, or frames all at one instant, span no time: no load figure (never NaN)
    def per_span(busy: np.ndarray) -> float | None:
        return float(busy.sum() / duration) if duration > 0 else None

    res["bus_load"] = {
        "exact": per_span(exact_time),
        "nominal": per_span(times["nominal"]),
        "worst_case": per_span(times["worst"]),
        "bits_exact": float((exact_time * bitrate).sum()) if not any_fd else None,
        "stuff_bits": float((exact_time * bitrate).sum() - times["nominal_bits"].sum())
        if not any_fd else None,
    }
    window = 0.1
    full = int(duration // window)
    edges = t[0] + window * np.arange(full + 1)
    if duration > full * window:  # the partial last window ends at the last frame
        edges = np.append(edges, t[-1])
    if edges.size >= 2:
        per, _ = np.histogram(t, bins=edges, weights=exact_time)
        widths = np.diff(edges)
        res["bus_load_windows"] = {"window_s": window,
                                   "t_s": [float(e - t[0]) for e in edges[:-1]],
                                   "width_s": [float(w) for w in widths],
                                   "load": [float(x / w) for x, w in zip(per, widths,
                                                                         strict=True)]}
        # the highest full window; a log shorter than one window has only its own span
        res["bus_load"]["max_window"] = (float(per[:full].max() / window) if full
                                         else res["bus_load"]["exact"])


def _messages(res: dict[str, Any], db: Any, t: np.ndarray, ids: np.ndarray,
              data: np.ndarray, dlc: np.ndarray, ext: np.ndarray, valid: np.ndarray,
              cycle_tolerance: float, cycle_override_s: float | None
              ) -> dict[tuple[str, int], np.ndarray]:
    """res["messages"] (per DBC message and axis) and res["unknown_ids"]; returns each
    message's frames (rows of the sorted log) by (name, axis)."""
    by_base: dict[int, Any] = {m.frame_id: m for m in db.messages}
    messages: dict[str, Any] = {}
    streams: dict[tuple[str, int], np.ndarray] = {}
    known = np.zeros(ids.size, dtype=bool)
    for base_id, m in by_base.items():
        for axis in range(AXIS_MASK + 1):
            fid = base_id | axis
            sel = np.nonzero(valid & ~ext & (ids == fid))[0]
            if sel.size == 0:
                continue
            known[sel] = True
            streams[(m.name, axis)] = sel
            cyc = cycle_override_s if (cycle_override_s and m.name != "EmulatorStatus"
                                       and m.name != "ControllerEstimates") else cycle_time_s(m)
            messages[message_key(m.name, axis)] = _message_entry(
                m, fid, t[sel], data[sel, :max(8, m.length)], dlc[sel], cyc, cycle_tolerance)
    res["messages"] = messages
    unknown = valid & ~known
    uid, ucount = np.unique(ids[unknown], return_counts=True)
    res["unknown_ids"] = {hex(int(i)): int(c) for i, c in zip(uid, ucount, strict=True)}
    return streams


def _message_entry(m: Any, fid: int, tt: np.ndarray, rows: np.ndarray, dlc: np.ndarray,
                   cyc: float | None, cycle_tolerance: float) -> dict[str, Any]:
    """One message's count, cycle times and violations, E2E states, lengths and signals."""
    iv = np.diff(tt)
    entry: dict[str, Any] = {"id": fid, "count": int(tt.size),
                             "cycle_time_s": _stats(iv), "expected_cycle_s": cyc}
    if cyc:
        lo, hi = (1 - cycle_tolerance) * cyc, (1 + cycle_tolerance) * cyc
        entry["cycle_violations"] = int(((iv < lo) | (iv > hi)).sum())
        gaps = iv > 2 * cyc
        entry["gaps"] = int(gaps.sum())
        entry["max_gap_s"] = float(iv.max()) if iv.size else None
    else:
        entry["cycle_violations"] = None
    good_len = dlc == m.length
    sig_names = {s.name for s in m.signals}
    if {"E2E_CRC", "E2E_Counter"} <= sig_names:
        crc_good = good_len & (e2e_p01_crc(rows, np.full(tt.size, fid)) == rows[:, 0])
        counter = (rows[:, 1] & 0x0F).astype(np.int64)
        entry["e2e"] = _e2e_states(counter, crc_good)
    entry["wrong_length"] = int((~good_len).sum())
    entry["signals"] = _signal_ranges(m, _words(rows), good_len)
    return entry


def _signal_ranges(m: Any, raw64: np.ndarray, good_len: np.ndarray) -> dict[str, Any]:
    """Min, max and out-of-range count of each decoded signal."""
    ranges = {}
    mux_sig = next((s for s in m.signals if s.is_multiplexer), None)
    mux_vals = _signal_values(raw64, mux_sig) if mux_sig is not None else None
    for s in m.signals:
        if s.name in ("E2E_CRC", "E2E_Counter") or s.byte_order != "little_endian":
            continue
        vals = _signal_values(raw64[good_len], s)
        if s.multiplexer_ids and mux_vals is not None:
            vals = vals[np.isin(mux_vals[good_len], s.multiplexer_ids)]
        if vals.size:
            lo_d = s.minimum if s.minimum is not None else -np.inf
            hi_d = s.maximum if s.maximum is not None else np.inf
            ranges[s.name] = {"min": float(vals.min()), "max": float(vals.max()),
                              "out_of_range": int(((vals < lo_d) | (vals > hi_d)).sum()),
                              "unit": s.unit}
    return ranges


def _latency_section(res: dict[str, Any], db: Any, t: np.ndarray, data: np.ndarray,
                     streams: dict[tuple[str, int], np.ndarray], deadline_s: float | None,
                     cycle_override_s: float | None) -> None:
    """Latency by sequence number, per axis and overall, and the deadline misses."""
    lat_all: list[np.ndarray] = []
    res["latency_by_axis"] = {}
    res["duplicate_answers"] = 0
    for axis in range(AXIS_MASK + 1):
        enc = streams.get(("EncoderSample", axis))
        cur = streams.get(("PhaseCurrents", axis))
        fd_sample = streams.get(("SensorSample", axis))
        if enc is None and fd_sample is not None:  # FD: one frame is both
            enc = cur = fd_sample
        cmd = streams.get(("VoltageCommand", axis))
        if enc is None or cur is None or cmd is None:
            continue
        lat, duplicates = _latency(t, data, enc, cur, cmd)
        res["duplicate_answers"] += duplicates
        if lat.size:
            lat_all.append(lat)
            res["latency_by_axis"][str(axis)] = _us(lat)
    lat = np.concatenate(lat_all) if lat_all else np.zeros(0)
    res["latency_us"] = _us(lat)
    dl = deadline_s if deadline_s is not None else (
        cycle_override_s or cycle_time_s(db.get_message_by_name("VoltageCommand")) or np.inf)
    res["deadline_s"] = dl
    res["deadline_misses"] = int((lat > dl).sum())
    if lat.size:
        hi = float(np.percentile(lat, 99.9)) * 1e6 or 1.0
        counts, edges = np.histogram(np.clip(lat * 1e6, 0, hi), bins=40, range=(0, hi))
        res["latency_histogram"] = {"edges_us": [float(e) for e in edges],
                                    "counts": [int(c) for c in counts]}


def _us(lat: np.ndarray) -> dict[str, float | int | None]:
    if lat.size == 0:
        return {"p50": None, "p99": None, "max": None, "count": 0}
    p50, p99 = np.percentile(lat, [50, 99])
    return {"p50": float(p50) * 1e6, "p99": float(p99) * 1e6, "max": float(lat.max()) * 1e6,
            "count": int(lat.size)}


def _unwrap(seq: np.ndarray, modulo: int) -> np.ndarray:
    d = np.diff(seq)
    d = (d + modulo // 2) % modulo - modulo // 2
    return np.concatenate([[seq[0]], seq[0] + np.cumsum(d)]) if seq.size else seq


def _latency(t: np.ndarray, data: np.ndarray, enc: np.ndarray, cur: np.ndarray,
             cmd: np.ndarray) -> tuple[np.ndarray, int]:
    """Each answered sample's first command receive time minus the send time of that sample's
    PhaseCurrents before it, and how many further answers to already answered samples came."""
    enc_seq = ((data[enc, 1].astype(np.int64) >> 4) | (data[enc, 2].astype(np.int64) << 4))
    cur_low = (data[cur, 1].astype(np.int64) >> 4) & 0xF
    cmd_seq = ((data[cmd, 1].astype(np.int64) >> 4) | (data[cmd, 2].astype(np.int64) << 4))
    # full sequence of each currents frame: the encoder frame just before it, same low nibble
    j = np.searchsorted(t[enc], t[cur], side="right") - 1
    ok = (j >= 0)
    j = np.clip(j, 0, None)
    ok &= (enc_seq[j] & 0xF) == cur_low
    if not ok.any():
        return np.zeros(0), 0
    cur_t = t[cur][ok]
    cur_u = _unwrap(enc_seq[j][ok], 4096)
    # for each command: the latest currents frame of the same sample sent before it
    k = np.searchsorted(cur_t, t[cmd], side="right") - 1
    valid = k >= 0
    k = np.clip(k, 0, None)
    # the answered sample is the one nearest the latest sent with that sequence number
    # (signed: a command stamped a hair before its own sample's frame still pairs with it)
    latest = cur_u[k]
    delta = (cmd_seq - latest + 2048) % 4096 - 2048
    target = latest + delta
    pos = np.searchsorted(cur_u, target, side="left")
    pos_ok = valid & (pos < cur_u.size)
    pos = np.clip(pos, 0, cur_u.size - 1)
    match = pos_ok & (cur_u[pos] == target)
    # the last currents frame of that sample up to the command (re-sends at start-up)
    last = np.searchsorted(cur_u, target, side="right") - 1
    last = np.where(delta <= 0, np.minimum(last, k), last)
    # a sample's latency is that of its first answer; later answers to the same sample (to
    # queued start-up offers or re-offers) are duplicates, not late answers
    first = np.zeros(cmd.size, dtype=bool)
    first[np.flatnonzero(match)[np.unique(target[match], return_index=True)[1]]] = True
    lat = t[cmd][first] - cur_t[last[first]]
    # a pair stamped in the wrong order by two clocks counts as zero latency, not as missing
    return np.maximum(lat, 0.0), int(match.sum() - first.sum())
