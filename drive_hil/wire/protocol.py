"""The wire protocol, derived from ``dbc/drive.dbc``.

Everything about a frame's layout comes from the DBC through cantools. For the hot path each
message gets a *compiled codec*: a small Python function generated from the message's signal
definitions (start bit, length, byte order, sign, scale, offset, range), equivalent to cantools'
own encode/decode but about ten times faster. ``tests/test_protocol.py`` checks the two agree
on random payloads for every message, so a change to the DBC cannot silently diverge.

CAN IDs carry the node id (axis 0..7) in their three lowest bits: the DBC lists axis 0.
"""

from __future__ import annotations

import enum
import importlib.resources
import math
import os
from collections.abc import Callable
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

from drive_hil.errors import ConfigError, SignalRangeError
from drive_hil.wire.e2e import crc_ok, protect
from drive_hil.wire.layout import DbcLayout, MessageLayout, SignalLayout, load_layout

if TYPE_CHECKING:  # the nodes run on the compiled layout and never import cantools
    import cantools
    from cantools.database.can import Message

__all__ = [
    "AXIS_BITS",
    "MAX_AXES",
    "Codec",
    "Protocol",
    "default_dbc_path",
    "load_database",
]

AXIS_BITS = 3
MAX_AXES = 1 << AXIS_BITS
AXIS_MASK = MAX_AXES - 1
E2E_SIGNALS = ("E2E_CRC", "E2E_Counter")


#: run.frame_format -> the DBC of that wire contract, and the variable that overrides it
FRAME_FORMATS = {"classic": ("drive.dbc", "DRIVE_HIL_DBC"),
                 "fd": ("drive_fd.dbc", "DRIVE_HIL_DBC_FD")}


def default_dbc_path(frame_format: str = "classic") -> Path:
    """``DRIVE_HIL_DBC`` (``DRIVE_HIL_DBC_FD`` for CAN FD) where set, else the DBC shipped
    inside the package (the repository's dbc/drive.dbc or dbc/drive_fd.dbc), found with
    importlib.resources wherever drive-hil is installed."""
    if frame_format not in FRAME_FORMATS:
        raise ConfigError(f"frame format {frame_format!r} is not one of classic, fd")
    name, var = FRAME_FORMATS[frame_format]
    env = os.environ.get(var)
    if env:
        return Path(env)
    return Path(str(importlib.resources.files("drive_hil") / "data" / "dbc" / name))


@cache
def _load_cached(path: str) -> cantools.database.can.Database:
    import cantools

    db = cantools.database.load_file(path, strict=True)
    if not isinstance(db, cantools.database.can.Database):
        raise ConfigError(f"{path} is not a CAN database")
    return db


def load_database(path: str | Path | None = None,
                  frame_format: str = "classic") -> cantools.database.can.Database:
    """The DBC as a cantools database (the analysis tools' view; the nodes use
    :func:`dbc_layout`)."""
    p = Path(path) if path is not None else default_dbc_path(frame_format)
    if not p.is_file():
        raise ConfigError(f"DBC file not found: {p}")
    try:
        db = _load_cached(str(p.resolve()))
    except Exception as exc:  # cantools raises several types for a bad file
        raise ConfigError(f"cannot load DBC {p}: {exc}") from exc
    return db


def dbc_layout(path: str | Path | None = None, frame_format: str = "classic") -> DbcLayout:
    """The DBC compiled to plain data (:mod:`drive_hil.wire.layout`)."""
    return load_layout(Path(path) if path is not None else default_dbc_path(frame_format))


def cycle_time_s(message: Message) -> float | None:
    """The message's cycle time: ``GenMsgCycleTimeUs`` (drive-hil's sub-millisecond attribute)
    where set, else the standard integer-millisecond ``GenMsgCycleTime``."""
    attrs = message.dbc.attributes if message.dbc is not None else {}
    us = attrs.get("GenMsgCycleTimeUs")
    if us is not None and us.value:
        return float(us.value) * 1e-6
    if message.cycle_time:
        return message.cycle_time * 1e-3
    return None


@dataclass(frozen=True)
class _SignalLayout:
    name: str
    start: int
    length: int
    signed: bool
    scale: float
    offset: float
    minimum: float
    maximum: float


def _plain(message: MessageLayout, s: SignalLayout) -> _SignalLayout:
    """One signal for the compiled codecs: little-endian integers only. The range is the
    DBC's, else what the raw bits can carry."""
    if not s["little_endian"] or s["is_float"]:
        raise ConfigError(f"{message['name']}.{s['name']}: the compiled codec handles "
                          "little-endian integer signals only")
    length, scale, offset = s["length"], s["scale"], s["offset"]
    raw_lo = -(1 << (length - 1)) if s["signed"] else 0
    raw_hi = (1 << (length - 1)) - 1 if s["signed"] else (1 << length) - 1
    lo = s["minimum"] if s["minimum"] is not None else raw_lo * scale + offset
    hi = s["maximum"] if s["maximum"] is not None else raw_hi * scale + offset
    return _SignalLayout(s["name"], s["start"], length, s["signed"], scale, offset,
                         float(lo), float(hi))


def _layouts(message: MessageLayout) -> list[_SignalLayout]:
    for s in message["signals"]:
        if s["is_multiplexer"] or s["multiplexer_ids"]:
            raise ConfigError(f"{message['name']}.{s['name']}: a multiplexed message has a "
                              "codec of its own (MuxCodec)")
    return [_plain(message, s) for s in message["signals"]]


def _signal_of(message: MessageLayout, name: str) -> SignalLayout:
    for s in message["signals"]:
        if s["name"] == name:
            return s
    raise ConfigError(f"DBC message {message['name']} lacks the signal {name}")


class Codec:
    """Compiled encoder/decoder of one message at one CAN ID (the E2E data id).

    ``pack(counter, **signals)`` takes the physical values by signal name (keyword-only, as
    the nodes write every frame), checks them against the DBC range, and returns the protected
    payload; a reordered DBC gives the same frames. ``pack(counter, *values)`` takes them in
    the DBC's order instead (for code that reads the order from :attr:`payload_signals`).
    ``unpack(data)`` returns the physical values of *all* signals in DBC order; use
    :meth:`check` for length, CRC and range.
    """

    def __init__(self, message: MessageLayout, frame_id: int) -> None:
        self.message = message
        self.name: str = message["name"]
        self.frame_id = frame_id
        self.length: int = message["length"]
        self.layouts = _layouts(message)
        self.signal_names: tuple[str, ...] = tuple(s.name for s in self.layouts)
        self.payload_signals: tuple[str, ...] = tuple(
            n for n in self.signal_names if n not in E2E_SIGNALS
        )
        self.limits: dict[str, tuple[float, float]] = {
            s.name: (s.minimum, s.maximum) for s in self.layouts
        }
        self.index = {n: i for i, n in enumerate(self.signal_names)}
        self.counter_index = self.index["E2E_Counter"]
        self.cycle_time_s = message["cycle_time_s"]
        self._pack_payload = self._compile_pack()
        self._pack_by_name = self._compile_pack_by_name()
        self.unpack: Callable[[bytes | bytearray], tuple[float, ...]] = self._compile_unpack(False)
        self._check: Callable[
            [bytes | bytearray], tuple[str, tuple[float, ...] | None]
        ] = self._compile_unpack(True)

    # -- code generation: one straight-line function per message, constants inlined --
    def _compile_pack(self) -> Callable[..., int]:
        payload = (f"v{i}" for i, n in enumerate(self.signal_names) if n not in E2E_SIGNALS)
        args = ["counter", *payload]
        lines = [f"def pack({', '.join(args)}):"]
        counter = next(s for s in self.layouts if s.name == "E2E_Counter")
        lines.append(f"    raw = (counter & {(1 << counter.length) - 1}) << {counter.start}")
        for i, s in enumerate(self.layouts):
            if s.name in E2E_SIGNALS:
                continue
            lines.append(f"    if not ({s.minimum!r} <= v{i} <= {s.maximum!r}):")
            lines.append(f"        _range({s.name!r}, v{i}, {s.minimum!r}, {s.maximum!r})")
            if s.scale == 1.0 and s.offset == 0.0:
                lines.append(f"    r = int(v{i})")
            else:
                lines.append(f"    r = round((v{i} - {s.offset!r}) / {s.scale!r})")
            lines.append(f"    raw |= (r & {(1 << s.length) - 1}) << {s.start}")
        lines.append("    return raw")
        ns: dict[str, Any] = {"_range": _range_error}
        exec("\n".join(lines), ns)
        return ns["pack"]

    def _compile_pack_by_name(self) -> Callable[..., int]:
        """``pack(counter, *, <signal>=...)``: keyword-only, named after the DBC's signals."""
        names = [n for n in self.signal_names if n not in E2E_SIGNALS]
        if not all(n.isidentifier() for n in names):
            raise ConfigError(f"{self.name}: signal names must be identifiers")
        src = (f"def pack(counter, *, {', '.join(names)}):\n"
               f"    return _positional(counter, {', '.join(names)})")
        ns: dict[str, Any] = {"_positional": self._pack_payload}
        exec(src, ns)
        return ns["pack"]

    def _compile_unpack(self, checked: bool) -> Callable[..., Any]:
        lines = ["def unpack(data):"]
        if checked:
            lines += [
                f"    if len(data) != {self.length}: return _WRONG_LENGTH",
                f"    if not _crc_ok(data, {self.frame_id}): return _WRONG_CRC",
            ]
        lines.append("    raw = int.from_bytes(data, 'little')")
        outs = []
        for i, s in enumerate(self.layouts):
            mask = (1 << s.length) - 1
            lines.append(f"    r{i} = (raw >> {s.start}) & {mask}")
            if s.signed:
                lines.append(f"    if r{i} & {1 << (s.length - 1)}: r{i} -= {1 << s.length}")
            if s.scale != 1.0 or s.offset != 0.0:
                lines.append(f"    r{i} = r{i} * {s.scale!r} + {s.offset!r}")
            if checked:
                # raw integers are always finite; only the DBC range can be violated
                lines.append(
                    f"    if not ({s.minimum!r} <= r{i} <= {s.maximum!r}): return _OUT_OF_RANGE"
                )
            outs.append(f"r{i}")
        values = f"({', '.join(outs)},)"
        lines.append(f"    return ('ok', {values})" if checked else f"    return {values}")
        ns: dict[str, Any] = {
            "_crc_ok": crc_ok,
            "_WRONG_LENGTH": ("wrong_length", None),
            "_WRONG_CRC": ("wrong_crc", None),
            "_OUT_OF_RANGE": ("out_of_range", None),
        }
        exec("\n".join(lines), ns)
        return ns["unpack"]

    def pack(self, counter: int, *values: float, **signals: float) -> bytearray:
        if signals:
            if values:
                raise TypeError(f"{self.name}: pack takes the signals by name or in order, "
                                "not both")
            raw = self._pack_by_name(counter, **signals)
        else:
            raw = self._pack_payload(counter, *values)
        buf = bytearray(raw.to_bytes(self.length, "little"))
        protect(buf, self.frame_id)
        return buf

    def pack_dict(self, counter: int, values: dict[str, float]) -> bytearray:
        missing = [n for n in self.payload_signals if n not in values]
        if missing:
            raise KeyError(f"{self.name}: missing signals {missing}")
        return self.pack(counter, **{n: values[n] for n in self.payload_signals})

    def clamp(self, name: str, value: float) -> float:
        lo, hi = self.limits[name]
        if value != value:  # NaN never reaches the wire
            raise SignalRangeError(f"{self.name}.{name} is NaN")
        return lo if value < lo else hi if value > hi else value

    def check(self, data: bytes | bytearray) -> tuple[str, tuple[float, ...] | None]:
        """Validate a received payload: ``("ok", values)`` or ``(reason, None)``.

        Reasons: ``wrong_length``, ``wrong_crc``, ``out_of_range``. Values are the physical
        values of all signals in DBC order.
        """
        return self._check(data)

    def decode_dict(self, data: bytes | bytearray) -> dict[str, float]:
        return dict(zip(self.signal_names, self.unpack(data), strict=True))

    def signal(self, name: str) -> SignalLayout:
        """The DBC's definition of one signal (unit, range, scale, value table)."""
        return _signal_of(self.message, name)


def _range_error(name: str, value: float, lo: float, hi: float) -> None:
    raise SignalRangeError(f"{name} = {value!r} outside the DBC range [{lo}, {hi}]")


class MuxCodec:
    """A multiplexed message (off the hot path): the multiplexer signal picks which signals
    the frame carries. E2E and the DBC range as for :class:`Codec`; an unknown multiplexer
    value is out of range."""

    def __init__(self, message: MessageLayout, frame_id: int) -> None:
        self.message = message
        self.name: str = message["name"]
        self.frame_id = frame_id
        self.length: int = message["length"]
        self.cycle_time_s = message["cycle_time_s"]
        self.mux_name = next(s["name"] for s in message["signals"] if s["is_multiplexer"])
        self._all = [(_plain(message, s), s["multiplexer_ids"]) for s in message["signals"]]
        self.limits: dict[str, tuple[float, float]] = {}
        for s in message["signals"]:
            lo = s["minimum"] if s["minimum"] is not None else -math.inf
            hi = s["maximum"] if s["maximum"] is not None else math.inf
            self.limits[s["name"]] = (float(lo), float(hi))
        self.signal_names = tuple(s["name"] for s in message["signals"])
        #: the DBC range in raw counts: a value at a bound decodes a hair outside it
        #: (65535 * 1e-5 > 0.65535), yet it is what a sender at that bound sends
        self._raw_limits = {lay.name: (math.ceil((lay.minimum - lay.offset) / lay.scale
                                                 - 1e-9),
                                       math.floor((lay.maximum - lay.offset) / lay.scale
                                                  + 1e-9))
                            for lay, _ in self._all}
        #: multiplexer value -> the signals of that frame, in DBC order
        self.frames: dict[int, tuple[_SignalLayout, ...]] = {
            mux: tuple(lay for lay, ids in self._all if ids is None or mux in ids)
            for mux in sorted({i for _, ids in self._all for i in ids or ()})}

    def signal(self, name: str) -> SignalLayout:
        return _signal_of(self.message, name)

    def pack(self, counter: int, mux: int, values: dict[str, float]) -> bytearray:
        """The frame of multiplexer value ``mux``: ``values`` holds exactly its signals."""
        if mux not in self.frames:
            _range_error(self.mux_name, mux, min(self.frames), max(self.frames))
        for name, v in values.items():
            lo, hi = self.limits[name]
            if not lo <= v <= hi:
                _range_error(name, v, lo, hi)
        given = {**values, "E2E_CRC": 0, "E2E_Counter": counter, self.mux_name: mux}
        names = {lay.name for lay in self.frames[mux]}
        if set(given) != names:
            raise KeyError(f"{self.name} {self.mux_name}={mux} carries "
                           f"{sorted(names - set(E2E_SIGNALS) - {self.mux_name})}, "
                           f"got {sorted(values)}")
        raw = 0
        for lay in self.frames[mux]:
            r = round((given[lay.name] - lay.offset) / lay.scale)
            raw |= (r & ((1 << lay.length) - 1)) << lay.start
        data = bytearray(raw.to_bytes(self.length, "little"))
        protect(data, self.frame_id)
        return data

    def check(self, data: bytes | bytearray) -> tuple[str, dict[str, float] | None]:
        if len(data) != self.length:
            return "wrong_length", None
        if not crc_ok(data, self.frame_id):
            return "wrong_crc", None
        raw = int.from_bytes(data, "little")
        mux_lay = next(lay for lay, _ in self._all if lay.name == self.mux_name)
        signals = self.frames.get((raw >> mux_lay.start) & ((1 << mux_lay.length) - 1))
        if signals is None:
            return "out_of_range", None
        values: dict[str, float] = {}
        for lay in signals:
            r = (raw >> lay.start) & ((1 << lay.length) - 1)
            if lay.signed and r & (1 << (lay.length - 1)):
                r -= 1 << lay.length
            lo, hi = self._raw_limits[lay.name]
            if not lo <= r <= hi:
                return "out_of_range", None
            values[lay.name] = (r if lay.scale == 1.0 and lay.offset == 0.0
                                else r * lay.scale + lay.offset)
        return "ok", values


class Protocol:
    """The message set of one axis: codecs by name, and classification of received IDs.

    ``frame_format`` "classic" reads dbc/drive.dbc (EncoderSample and PhaseCurrents, 8-byte
    frames); "fd" reads dbc/drive_fd.dbc, whose one CAN FD SensorSample carries both: there
    :attr:`encoder` and :attr:`currents` are that one codec (the signals keep their names).
    """

    COMMAND = "VoltageCommand"
    ENCODER = "EncoderSample"
    CURRENTS = "PhaseCurrents"
    SENSOR = "SensorSample"
    STATUS = "EmulatorStatus"
    TIMING = "EmulatorTiming"
    ESTIMATES = "ControllerEstimates"
    REQUEST = "DriveRequest"

    #: value tables the nodes act on: (message, signal) -> names that must be in it
    REQUIRED_VALUES: ClassVar[dict[tuple[str, str], tuple[str, ...]]] = {
        ("EmulatorStatus", "DriveState"): ("INIT", "RUNNING", "SAFE_STATE", "FINISHED"),
        ("EmulatorStatus", "FaultCode"): ("NONE", "COMMAND_TIMEOUT", "OVERCURRENT",
                                          "OVERSPEED", "PEER_LOST"),
        ("DriveRequest", "Request"): ("NONE", "RESET_FAULT"),
        ("VoltageCommand", "OutputEnable"): ("OFF", "ON"),
        ("ControllerEstimates", "EstimateSet"): (),
        ("EmulatorTiming", "RunMode"): ("LOCKSTEP", "REALTIME"),
        ("EmulatorTiming", "FrameFormat"): ("CLASSIC", "FD"),
    }

    def __init__(self, axis: int = 0, dbc: str | Path | None = None,
                 frame_format: str = "classic") -> None:
        if not 0 <= axis < MAX_AXES:
            raise ConfigError(f"axis must be within 0..{MAX_AXES - 1}, got {axis}")
        self.axis = axis
        self.fd = frame_format == "fd"
        self.layout = dbc_layout(dbc, frame_format)
        self.messages = {m["name"]: m for m in self.layout["messages"]}
        self.codecs: dict[str, Codec] = {}
        self.mux_codecs: dict[str, MuxCodec] = {}
        for m in self.layout["messages"]:
            if m["frame_id"] & AXIS_MASK:
                raise ConfigError(f"DBC message {m['name']} must have node bits 0 "
                                  "(axis 0 ID)")
            if m["multiplexed"]:
                self.mux_codecs[m["name"]] = MuxCodec(m, m["frame_id"] | axis)
            else:
                self.codecs[m["name"]] = Codec(m, m["frame_id"] | axis)
        sensors = (self.SENSOR,) if self.fd else (self.ENCODER, self.CURRENTS)
        for name in (self.COMMAND, *sensors, self.STATUS, self.TIMING, self.ESTIMATES,
                     self.REQUEST):
            if name not in self.codecs and name not in self.mux_codecs:
                raise ConfigError(f"DBC lacks the message {name}"
                                  + (" (run.frame_format fd needs the FD DBC)" if self.fd
                                     else ""))
        self.by_id: dict[int, Codec | MuxCodec] = {c.frame_id: c for c in self.codecs.values()}
        self.by_id.update({c.frame_id: c for c in self.mux_codecs.values()})
        self.by_id_name = {c.name: c.frame_id for c in self.by_id.values()}
        self.command = self.codecs[self.COMMAND]
        #: the frames that carry a sample, in the order the emulator sends them
        self.sensor_names: tuple[str, ...] = sensors
        self.encoder = self.codecs[sensors[0]]
        self.currents = self.codecs[sensors[-1]]
        self.status = self.codecs[self.STATUS]
        self.timing = self.codecs[self.TIMING]
        self.estimates = self.mux_codecs[self.ESTIMATES]
        self.request = self.codecs[self.REQUEST]
        # enums from the DBC's value tables
        enums = {key: value_enum(self.messages[key[0]], key[1], needed)
                 for key, needed in self.REQUIRED_VALUES.items()}
        self.drive_state: Any = enums["EmulatorStatus", "DriveState"]
        self.fault_code: Any = enums["EmulatorStatus", "FaultCode"]
        self.request_code: Any = enums["DriveRequest", "Request"]
        self.output_enable: Any = enums["VoltageCommand", "OutputEnable"]
        self.estimate_set: Any = enums["ControllerEstimates", "EstimateSet"]
        self.run_mode: Any = enums["EmulatorTiming", "RunMode"]
        self.frame_format_code: Any = enums["EmulatorTiming", "FrameFormat"]
        # sequence moduli and the encoder's resolution, from the signals' lengths and scales
        self.seq_modulo = 1 << self._signal(self.encoder.name, "SampleSeq")["length"]
        if 1 << self._signal(self.COMMAND, "AnswersSeq")["length"] != self.seq_modulo:
            raise ConfigError("DBC: AnswersSeq and SampleSeq must have the same length")
        # classic: PhaseCurrents carries SampleSeq's low bits; FD: one frame, the whole number
        self.seq_low_mask = (self.seq_modulo - 1 if self.fd else
                             (1 << self._signal(self.CURRENTS, "SampleSeqLow")["length"]) - 1)
        angle = self._signal(self.encoder.name, "RotorAngle")
        self.encoder_counts = 1 << angle["length"]
        self.angle_resolution = float(angle["scale"])

    def _signal(self, message: str, signal: str) -> SignalLayout:
        return _signal_of(self.messages[message], signal)

    def signal(self, message: str, signal: str) -> SignalLayout:
        """The DBC's definition of one signal of one message."""
        if message not in self.messages:
            raise ConfigError(f"DBC lacks the message {message}")
        return self._signal(message, signal)

    def seq_delta(self, newer: int, older: int) -> int:
        """Signed distance between two sequence numbers, in -modulo/2 .. modulo/2 - 1."""
        return seq_delta(newer, older, self.seq_modulo)

    def emulator_rx_ids(self) -> tuple[int, ...]:
        """What an emulator of this axis receives (``run.receive_filters``)."""
        return (self.command.frame_id, self.request.frame_id, self.estimates.frame_id)

    def controller_rx_ids(self) -> tuple[int, ...]:
        """What a controller of this axis receives (``run.receive_filters``)."""
        return tuple(dict.fromkeys((self.encoder.frame_id, self.currents.frame_id,
                                    self.status.frame_id, self.timing.frame_id)))

    def all_axes_ids(self) -> set[int]:
        return {m["frame_id"] | a for m in self.layout["messages"] for a in range(MAX_AXES)}



def value_enum(message: MessageLayout, signal: str, needed: tuple[str, ...] = ()) -> Any:
    """An IntEnum of a signal's DBC value table (``VAL_``); ``needed`` names must be in it."""
    choices = _signal_of(message, signal)["choices"]
    missing = [n for n in needed if n not in choices]
    if missing:
        raise ConfigError(f"DBC {message['name']}.{signal} lacks the values "
                          f"{', '.join(missing)}")
    return enum.IntEnum(signal, choices)


def seq_delta(newer: int, older: int, modulo: int = 4096) -> int:
    """Signed distance between two sequence numbers modulo ``modulo``."""
    d = (newer - older) % modulo
    return d - modulo if d >= modulo // 2 else d

