"""Every fault kind drive-hil injects, in one place: its fields, where it applies, how it is
applied and how its detection is counted.

Wire faults are applied by the node that *sends* the targeted frames (the emulator for the
sensor direction, the controller for the command direction), between encoding and the send,
so the receiver sees exactly what a faulty bus or a faulty sender would give it. Plant faults
(encoder, current sensor, open phase, parameter drift) change what the emulator measures or
simulates. Each injection is counted; the receiver's own checks (AUTOSAR E2E states, timing
monitors, lost and late commands) count the detections, and ``report.json`` puts both side by
side (:func:`fault_table`).

A wire fault's signature in the receiver (what "detected" counts):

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
counter's range. A plant fault's ``detected`` is null: nothing on the wire says so.

All state is per run: a :class:`WireFaults` or :class:`PlantFaults` belongs to one node.
"""

from __future__ import annotations

import dataclasses
import heapq
import math
import random
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

from drive_hil.errors import ConfigError
from drive_hil.summaries import ControllerSummary, EmulatorSummary
from drive_hil.wire.e2e import COUNTER_MODULO, protect
from drive_hil.wire.protocol import Protocol

WIRE_FAULTS = ("drop", "delay", "duplicate", "reorder", "corrupt", "wrong_counter", "wrong_crc",
               "burst_loss", "silence")
#: plant fault kind -> the part of the emulator it acts on (its ``target``)
PLANT_FAULTS = {"stuck_encoder": "encoder", "encoder_noise": "encoder",
                "encoder_offset": "encoder", "current_sensor_gain": "currents",
                "current_sensor_offset": "currents", "open_phase": "plant",
                "parameter_drift": "plant"}
SENSOR_FAULTS = ("stuck_encoder", "encoder_noise", "encoder_offset", "current_sensor_gain",
                 "current_sensor_offset")

SENSOR_MESSAGES = (Protocol.ENCODER, Protocol.CURRENTS, Protocol.SENSOR, Protocol.STATUS)
COMMAND_MESSAGES = (Protocol.COMMAND, Protocol.ESTIMATES, Protocol.REQUEST)


def _choice(*values: str) -> dict[str, Any]:
    return {"choices": values}


@dataclass(frozen=True)
class FaultConfig:
    """One ``[[faults]]`` table: what, where, when, how much."""

    kind: str = field(default="drop", metadata=_choice(*WIRE_FAULTS, *PLANT_FAULTS))
    #: a message name, ``sensor`` / ``command`` (a whole direction) for wire faults; the
    #: sensor (``encoder``, ``currents``) or ``plant`` for plant faults
    target: str = "sensor"
    start_s: float = field(default=0.0, metadata={"min": 0.0})
    end_s: float = field(default=math.inf, metadata={"min": 0.0, "unbounded": True})
    #: drop: per frame; corrupt, duplicate, reorder, wrong_counter, wrong_crc, delay: per frame
    probability: float = field(default=1.0, metadata={"min": 0.0, "max": 1.0})
    #: delay: how long a frame is held (wall time)
    delay_s: float = field(default=0.0, metadata={"min": 0.0})
    #: burst_loss: frames lost in one burst (below 15, the E2E counter's range)
    count: int = field(default=1, metadata={"min": 1, "max": 13})
    #: burst_loss: one burst every interval_s from start_s
    interval_s: float = field(default=math.inf,
                              metadata={"min": 0.0, "exclusive": True, "unbounded": True})
    #: corrupt: XOR mask applied to payload byte ``byte``
    mask: int = field(default=0x10, metadata={"min": 1, "max": 255})
    byte: int = field(default=3, metadata={"min": 1, "max": 7})
    #: plant faults: offset [rad or A], gain factor, noise std [rad], drift rate [1/s]
    value: float = 0.0
    #: current_sensor_* and open_phase: phase a, b, c (or all)
    phase: str = field(default="a", metadata=_choice("a", "b", "c", "all"))
    #: parameter_drift: which parameter drifts (relative rate ``value`` per second)
    #: (the motor kind's DRIFTABLE names: drive_hil.models.<kind>; any other is refused)
    parameter: str = "r_s"
    #: command-side wire faults: who applies them. "sender": drive-hil's controller as it
    #: sends; "emulator": the emulator as it receives (any controller, a foreign one too);
    #: "auto": the emulator when it runs alone (drive-hil emulator), else the sender.
    #: Sensor-side faults are always applied by the emulator as it sends.
    applied_by: str = field(default="auto", metadata=_choice("auto", "sender", "emulator"))

    def active(self, t: float) -> bool:
        return self.start_s <= t < self.end_s


def targets_of(f: FaultConfig) -> tuple[str, ...]:
    if f.target == "sensor":
        return SENSOR_MESSAGES[:3]  # the periodic sensor frames (classic or FD)
    if f.target == "command":
        return COMMAND_MESSAGES[:1]
    return (f.target,)


def direction_of(f: FaultConfig) -> str:
    return "sensor" if targets_of(f)[0] in SENSOR_MESSAGES else "command"


def validate_faults(faults: tuple[FaultConfig, ...]) -> None:
    """The checks no single field can make (a :class:`ConfigError` naming the fault)."""
    for i, f in enumerate(faults):
        where = f"faults[{i}] ({f.kind})"
        if f.end_s <= f.start_s:
            raise ConfigError(f"{where}: end_s must be after start_s")
        if f.kind in WIRE_FAULTS:
            if f.target not in ("sensor", "command", *SENSOR_MESSAGES, *COMMAND_MESSAGES):
                raise ConfigError(f"{where}: target {f.target!r} is not a message name, "
                                  "'sensor' or 'command'")
            if f.kind == "delay" and f.delay_s <= 0:
                raise ConfigError(f"{where}: delay needs delay_s > 0")
            if f.applied_by == "emulator" and direction_of(f) != "command":
                raise ConfigError(f"{where}: applied_by = \"emulator\" is for command-side "
                                  "faults (the emulator applies sensor-side ones as it sends)")
            if f.applied_by == "emulator" and f.kind in ("reorder", "silence"):
                raise ConfigError(f"{where}: the emulator applies drop, burst_loss, delay, "
                                  "corrupt, wrong_counter, wrong_crc and duplicate on receive")
        else:
            want = PLANT_FAULTS[f.kind]
            if f.target not in (want, "sensor", "plant"):
                raise ConfigError(f"{where}: target must be {want!r}")
            if f.kind == "open_phase" and f.phase == "all":
                raise ConfigError(f"{where}: open_phase takes one phase (a, b or c)")


# ------------------------------------------------------------------------------ wire faults


class WireFaults:
    """The wire faults of one sending node. ``sent(name, data, now_s, wall_s)`` returns the
    payloads to put on the bus now (possibly none, possibly several); ``due(wall_s)`` the
    delayed ones whose time has come. Simulated time decides when a fault is active.
    ``frame_ids`` (message name -> CAN ID) re-protects a frame whose counter is shifted."""

    def __init__(self, faults: tuple[FaultConfig, ...], direction: str, seed: int,
                 frame_ids: dict[str, int], on_receive: bool = False) -> None:
        self.faults = [(i, f) for i, f in enumerate(faults)
                       if f.kind in WIRE_FAULTS and direction_of(f) == direction
                       and (direction == "sensor"
                            or (f.applied_by == "emulator") == on_receive)]
        #: (fault index, simulated time) of every injection, in order
        self.log: list[tuple[int, float]] = []
        self.frame_ids = dict(frame_ids)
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
            if not f.active(now_s):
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
                    self._hit(i, now_s)
                continue
            if k == "burst_loss":
                # bursts start at start_s + n * interval_s; each drops the next `count` frames
                next_t, left = self._burst.get(i, (f.start_s, 0))
                if now_s >= next_t:
                    left = f.count
                    next_t += f.interval_s
                if left > 0:
                    self._hit(i, now_s)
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
            self._hit(i, now_s)
            if k == "drop":
                pass
            elif k == "duplicate":
                res += [(name, data), (name, data)]
            elif k == "reorder":
                self._held[(i, name)] = data
            elif k in ("corrupt", "wrong_crc"):
                b = bytearray(data)
                if k == "corrupt":
                    b[f.byte] ^= f.mask
                else:
                    b[0] ^= 0x5A
                res.append((name, bytes(b)))
            elif k == "wrong_counter":
                res.append((name, self._counter_shifted(data, name, 7)))
            elif k == "delay":
                self._seq += 1
                heapq.heappush(self._delayed, (wall_s + f.delay_s, self._seq, name, data))
        return res

    def _hit(self, i: int, now_s: float) -> None:
        self.injected[i] += 1
        self.log.append((i, now_s))

    def next_due(self) -> float | None:
        """Wall time of the next delayed frame, or None."""
        return self._delayed[0][0] if self._delayed else None

    def _counter_shifted(self, data: bytes, name: str, shift: int) -> bytes:
        """The same payload with the E2E counter moved ahead and a valid CRC."""
        b = bytearray(data)
        c = ((b[1] & 0x0F) + shift) % COUNTER_MODULO
        b[1] = (b[1] & 0xF0) | c
        protect(b, self.frame_ids[name])
        return bytes(b)

    def due(self, wall_s: float) -> list[tuple[str, bytes]]:
        out = []
        while self._delayed and self._delayed[0][0] <= wall_s:
            _, _, name, data = heapq.heappop(self._delayed)
            out.append((name, data))
        return out


# ----------------------------------------------------------------------------- plant faults


class PlantFaults:
    """The plant faults of one emulator run: sensor faults on the raw encoder count and phase
    currents, and plant faults (open phase, parameter drift) on the adapter."""

    def __init__(self, faults: tuple[FaultConfig, ...], seed: int) -> None:
        self.faults = [(i, f) for i, f in enumerate(faults) if f.kind in PLANT_FAULTS]
        self.sensor_faults = [(i, f) for i, f in self.faults if f.kind in SENSOR_FAULTS]
        self.injected = dict.fromkeys(range(len(faults)), 0)
        self.rng = random.Random(seed)
        self._stuck_counts: dict[int, int] = {}
        self.active = bool(self.faults)

    def sensors(self, t: float, counts: int, resolution: float, modulo: int,
                currents: tuple[float, float, float]) -> tuple[int, tuple[float, float, float]]:
        """The encoder count (``modulo`` counts per turn of ``resolution`` rad) and the phase
        currents as the faulty sensors report them at time t."""
        ia, ib, ic = currents
        for i, f in self.sensor_faults:
            if not f.active(t):
                self._stuck_counts.pop(i, None)
                continue
            k = f.kind
            if k == "stuck_encoder":
                counts = self._stuck_counts.setdefault(i, counts)
            elif k == "encoder_noise":
                counts = round(counts + self.rng.gauss(0.0, f.value) / resolution) % modulo
            elif k == "encoder_offset":
                counts = round(counts + f.value / resolution) % modulo
            else:
                g = f.value if k == "current_sensor_gain" else 1.0
                o = f.value if k == "current_sensor_offset" else 0.0
                if f.phase in ("a", "all"):
                    ia = ia * g + o
                if f.phase in ("b", "all"):
                    ib = ib * g + o
                if f.phase in ("c", "all"):
                    ic = ic * g + o
            self.injected[i] += 1
        return counts, (ia, ib, ic)

    def plant(self, adapter: Any, x: tuple[float, ...], t: float
              ) -> tuple[tuple[float, ...], Callable[..., Any] | None]:
        """Open phases and parameter drift at time t: the state (an open phase's current may
        be forced) and a new stepper where the parameters changed (else None)."""
        step = None
        for i, f in self.faults:
            if not f.active(t):
                continue
            if f.kind == "open_phase":
                x = adapter.open_phase(x, f.phase)
                self.injected[i] += 1
            elif f.kind == "parameter_drift":
                adapter.drift(f.parameter, 1.0 + f.value * (t - f.start_s))
                step = adapter.stepper()
                self.injected[i] += 1
        return x, step


# -------------------------------------------------------------------------------- detection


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


def with_fault_roles(faults: tuple[FaultConfig, ...], emulator_alone: bool
                     ) -> tuple[FaultConfig, ...]:
    """``applied_by = "auto"`` resolved: command-side faults go to the emulator when it runs
    alone (the controller under test would not apply them), else to the sender."""
    who = "emulator" if emulator_alone else "sender"
    return tuple(dataclasses.replace(f, applied_by=who)
                 if f.applied_by == "auto" and f.kind in WIRE_FAULTS
                 and direction_of(f) == "command" else f for f in faults)


def fault_table(faults: tuple[FaultConfig, ...], emu: EmulatorSummary,
                ctrl: ControllerSummary | None) -> list[dict[str, Any]]:
    """One entry per configured fault: injected by the sender, detected by the receiver."""
    out = []
    c: dict[str, Any] = dict(ctrl) if ctrl is not None else {}
    for i, f in enumerate(faults):
        key = str(i)
        injected = (int(emu.get("faults_injected", {}).get(key, 0))
                    + int(c.get("faults_injected", {}).get(key, 0)))
        # a plant fault acts on its own part (encoder, currents or plant), whatever the
        # loose target it was given
        target = PLANT_FAULTS.get(f.kind, f.target) if f.kind not in WIRE_FAULTS else f.target
        entry: dict[str, Any] = {"kind": f.kind, "target": target, "start_s": f.start_s,
                                 "end_s": f.end_s if math.isfinite(f.end_s) else None,
                                 "injected": injected, "detected": None}
        reaction = (emu.get("fault_reactions") or {}).get(key)
        if reaction is not None:  # what the controller under test did about each injection
            entry["controller_reaction"] = reaction
        if f.kind in WIRE_FAULTS:
            direction = direction_of(f)
            receiver = c if direction == "sensor" else emu
            timing = receiver.get("timing", {})
            extra = {
                "timeouts": {m: t.get("no_new_data", 0) for m, t in timing.items()},
                "late_intervals": {m: t.get("late", 0) for m, t in timing.items()},
                "lost": emu["commands"]["lost"] if direction == "command"
                else c.get("incomplete_samples", 0),
                "lost_or_late_commands": emu["commands"]["lost"] + emu["commands"]["late"],
            }
            entry["direction"] = direction
            # a foreign controller reports nothing: its detections are unknown (None), and
            # what it did shows in controller_reaction
            entry["detected"] = (None if direction == "sensor" and ctrl is None
                                 else detected(f, receiver.get("e2e", {}), extra))
        out.append(entry)
    return out


class FaultReactions:
    """What the controller under test did about each injection (report.json
    ``fault_reactions``): fault index -> reaction -> count, and the samples watched until the
    answer to them comes (sample k -> [(fault index, direction)]).

    Sensor faults: ``safe_answer`` (OutputEnable off), ``normal_answer``, or ``no_answer`` (it
    answered a later sample, or nothing). Command faults (its command lost or spoiled):
    ``sample_answered`` (a valid command for that sample came after all: an answer to the
    sample offered again, a copy), ``later_sample_answered`` (its next valid command was for a
    later sample), ``_safe`` appended when OutputEnable was off, or ``no_valid_answer``.
    ``drive_request``: it asked for a reset after injections."""

    def __init__(self) -> None:
        self.counts: dict[int, dict[str, int]] = {}
        self.watched: dict[int, list[tuple[int, str]]] = {}

    @property
    def watching(self) -> bool:
        return bool(self.watched)

    def watch(self, k: int, fault: int, direction: str) -> None:
        """Sample k was hit by ``fault`` (direction "sensor" or "command")."""
        entry = self.watched.setdefault(k, [])
        if (fault, direction) not in entry:
            entry.append((fault, direction))

    def react(self, fault: int, what: str) -> None:
        counts = self.counts.setdefault(fault, {})
        counts[what] = counts.get(what, 0) + 1

    def answered(self, k: int, enabled: bool) -> None:
        """A valid command answering sample k came (OutputEnable on or off)."""
        for j in [j for j in self.watched if j <= k]:
            for fault, direction in self.watched.pop(j):
                if direction == "sensor" and j == k:
                    self.react(fault, "normal_answer" if enabled else "safe_answer")
                elif direction == "sensor":
                    self.react(fault, "no_answer")  # a later sample was answered instead
                else:
                    self.react(fault, ("sample_answered" if j == k
                                       else "later_sample_answered") + ("" if enabled
                                                                        else "_safe"))

    def drive_request(self, faults: Iterable[int]) -> None:
        """A reset was asked for after these faults were injected: the controller noticed."""
        for fault in faults:
            self.react(fault, "drive_request")

    def final(self, injected: Iterable[int]) -> dict[int, dict[str, int]]:
        """The reactions at the end: a watched sample no valid answer came for is one."""
        for entries in self.watched.values():
            for fault, direction in entries:
                self.react(fault, "no_answer" if direction == "sensor" else "no_valid_answer")
        self.watched.clear()
        return {i: dict(sorted(self.counts.get(i, {}).items())) for i in sorted(injected)}
