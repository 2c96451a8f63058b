"""Fault injection: ``[[faults]]`` tables of a scenario.

Wire faults are applied by the node that *sends* the targeted frames (the emulator for the
sensor direction, the controller for the command direction), between encoding and
``bus.send``, so the receiver sees exactly what a faulty bus or a faulty sender would give it.
Each injection is counted; the receiver's own checks (AUTOSAR E2E states, timing monitors,
lost and late commands) count the detections, and ``report.json`` puts both side by side.

A fault's signature in the receiver (what "detected" counts):

- drop, burst_loss: frames not sent / frames found missing from counter gaps (E2E ``lost``)
- duplicate: extra copies sent / REPEATED
- reorder: frames sent after their successor / WRONGSEQUENCE
- corrupt, wrong_crc: frames with a bad CRC / WRONGCRC
- wrong_counter: frames sent with the counter 7 ahead, CRC valid / WRONGSEQUENCE
- silence: windows of silence / 1 when the receiver saw cycles with no new data (real time),
  or lost commands or incomplete samples (lockstep)
- delay: frames held back / frames received after their cycle (real time: intervals above
  (1 + tolerance) x cycle), or commands lost or late

For drop, burst_loss, duplicate, reorder, corrupt, wrong_counter and wrong_crc on protected
frames detected equals injected (tests/test_faults.py); a burst stays below 15 frames, the
counter's range. Plant faults (encoder, current sensor, open phase, parameter drift) change what
the emulator measures or simulates; their ``detected`` is null: nothing on the wire says so.
"""

from __future__ import annotations

import heapq
import random
from typing import TYPE_CHECKING, Any

from drive_hil.errors import ConfigError
from drive_hil.scenario import PLANT_FAULTS, WIRE_FAULTS, FaultConfig

if TYPE_CHECKING:
    from drive_hil.scenario import Scenario

SENSOR_MESSAGES = ("EncoderSample", "PhaseCurrents", "EmulatorStatus")
COMMAND_MESSAGES = ("VoltageCommand", "ControllerEstimates", "DriveRequest")
PLANT_TARGETS = ("encoder", "currents", "plant")


def targets_of(f: FaultConfig) -> tuple[str, ...]:
    if f.target == "sensor":
        return SENSOR_MESSAGES[:2]  # the periodic sensor frames
    if f.target == "command":
        return COMMAND_MESSAGES[:1]
    return (f.target,)


def direction_of(f: FaultConfig) -> str:
    return "sensor" if targets_of(f)[0] in SENSOR_MESSAGES else "command"


def validate_faults(sc: Scenario) -> None:
    for i, f in enumerate(sc.faults):
        where = f"faults[{i}] ({f.kind})"
        if f.end_s <= f.start_s:
            raise ConfigError(f"{where}: end_s must be after start_s")
        if f.kind in WIRE_FAULTS:
            ok = f.target in ("sensor", "command", *SENSOR_MESSAGES, *COMMAND_MESSAGES)
            if not ok:
                raise ConfigError(f"{where}: target {f.target!r} is not a message name, "
                                  "'sensor' or 'command'")
            if f.kind == "delay" and f.delay_s <= 0:
                raise ConfigError(f"{where}: delay needs delay_s > 0")
        elif f.kind in PLANT_FAULTS:
            want = {"stuck_encoder": "encoder", "encoder_noise": "encoder",
                    "encoder_offset": "encoder", "current_sensor_gain": "currents",
                    "current_sensor_offset": "currents", "open_phase": "plant",
                    "parameter_drift": "plant"}[f.kind]
            if f.target not in (want, "sensor", "plant"):
                raise ConfigError(f"{where}: target must be {want!r}")
            if f.kind == "open_phase" and f.phase == "all":
                raise ConfigError(f"{where}: open_phase takes one phase (a, b or c)")


class WireFaults:
    """The wire faults of one sending node. ``sent(name, data, now_s, wall_s)`` returns the
    payloads to put on the bus now (possibly none, possibly several); ``due(wall_s)`` the
    delayed ones whose time has come. Simulated time decides when a fault is active."""

    def __init__(self, faults: tuple[FaultConfig, ...], direction: str, seed: int) -> None:
        self.faults = [(i, f) for i, f in enumerate(faults)
                       if f.kind in WIRE_FAULTS and direction_of(f) == direction]
        self.injected = dict.fromkeys(range(len(faults)), 0)
        self.rng = random.Random(seed * 7919 + (1 if direction == "sensor" else 2))
        self._held: dict[tuple[int, str], bytes] = {}  # reorder: frame waiting for its successor
        self._delayed: list[tuple[float, int, str, bytes]] = []
        self._burst: dict[int, tuple[float, int]] = {}  # fault -> (next burst, frames left)
        self._silent_windows: set[int] = set()
        self._seq = 0
        self.active = bool(self.faults)

    def sent(self, name: str, data: bytes, now_s: float, wall_s: float) -> list[tuple[str, bytes]]:
        out: list[tuple[str, bytes]] = [(name, data)]
        for i, f in self.faults:
            if name not in targets_of(f):
                continue
            if not (f.start_s <= now_s < f.end_s):
                held = self._held.pop((i, name), None)
                if held is not None:  # the window closed on a held frame: release it late
                    out.append((name, held))
                continue
            out = self._apply(i, f, out, now_s, wall_s)
        return out

    def _apply(self, i: int, f: FaultConfig, frames: list[tuple[str, bytes]], now_s: float,
               wall_s: float) -> list[tuple[str, bytes]]:
        k = f.kind
        res: list[tuple[str, bytes]] = []
        for name, data in frames:
            hit = self.rng.random() < f.probability
            if k == "silence":
                if i not in self._silent_windows:
                    self._silent_windows.add(i)
                    self.injected[i] += 1
                continue
            if k == "burst_loss":
                # bursts start at start_s + n * interval_s; each drops the next `count` frames
                next_t, left = self._burst.get(i, (f.start_s, 0))
                if now_s >= next_t:
                    left = f.count
                    next_t += f.interval_s
                if left > 0:
                    self.injected[i] += 1
                    left -= 1
                    self._burst[i] = (next_t, left)
                    continue
                self._burst[i] = (next_t, left)
                res.append((name, data))
                continue
            if k == "reorder" and (i, name) in self._held:
                # the held frame goes out right after its successor, whatever this one draws
                res += [(name, data), (name, self._held.pop((i, name)))]
                continue
            if not hit:
                res.append((name, data))
                continue
            if k == "drop":
                self.injected[i] += 1
            elif k == "duplicate":
                self.injected[i] += 1
                res += [(name, data), (name, data)]
            elif k == "reorder":
                self._held[(i, name)] = data
                self.injected[i] += 1
            elif k in ("corrupt", "wrong_crc"):
                self.injected[i] += 1
                b = bytearray(data)
                if k == "corrupt":
                    b[f.byte] ^= f.mask
                else:
                    b[0] ^= 0x5A
                res.append((name, bytes(b)))
            elif k == "wrong_counter":
                self.injected[i] += 1
                res.append((name, _with_counter_shift(data, name, 7)))
            elif k == "delay":
                self.injected[i] += 1
                self._seq += 1
                heapq.heappush(self._delayed, (wall_s + f.delay_s, self._seq, name, data))
        return res

    def due(self, wall_s: float) -> list[tuple[str, bytes]]:
        out = []
        while self._delayed and self._delayed[0][0] <= wall_s:
            _, _, name, data = heapq.heappop(self._delayed)
            out.append((name, data))
        return out


_FRAME_IDS: dict[str, int] = {}


def _with_counter_shift(data: bytes, name: str, shift: int) -> bytes:
    """The same payload with the E2E counter moved ahead and a valid CRC."""
    from drive_hil.wire.e2e import COUNTER_MODULO, protect

    b = bytearray(data)
    c = ((b[1] & 0x0F) + shift) % COUNTER_MODULO
    b[1] = (b[1] & 0xF0) | c
    fid = _FRAME_IDS[name]
    protect(b, fid)
    return bytes(b)


def register_ids(ids: dict[str, int]) -> None:
    _FRAME_IDS.update(ids)


def detected(f: FaultConfig, e2e: dict[str, dict[str, int]], extra: dict[str, Any]) -> int:
    """Detections of fault ``f``'s signature in the receiver's counters (see the table)."""
    msgs = targets_of(f)
    if f.kind in ("drop", "burst_loss"):
        return sum(e2e.get(m, {}).get("lost", 0) for m in msgs)
    if f.kind == "duplicate":
        return sum(e2e.get(m, {}).get("REPEATED", 0) for m in msgs)
    if f.kind in ("reorder", "wrong_counter"):
        return sum(e2e.get(m, {}).get("WRONGSEQUENCE", 0) for m in msgs)
    if f.kind in ("corrupt", "wrong_crc"):
        return sum(e2e.get(m, {}).get("WRONGCRC", 0) for m in msgs)
    if f.kind == "silence":
        n = sum(extra.get("timeouts", {}).get(m, 0) for m in msgs)
        return 1 if n or extra.get("lost", 0) else 0
    if f.kind == "delay":
        late = sum(extra.get("late_intervals", {}).get(m, 0) for m in msgs)
        return late or int(extra.get("lost_or_late_commands", 0))
    return 0
