"""A lean frame link on UDP multicast, wire-compatible with python-can's ``udp_multicast``.

Each frame is one datagram holding python-can's msgpack map (``can.interfaces.udp_multicast``
packs the same eleven keys), so ``python -m can.logger -i udp_multicast``, ``can.viewer`` and
``cantools monitor`` on the same group and port see every frame, and a python-can peer can
talk to a drive-hil node. What differs is the path: one ``sendto`` of bytes built from
precomputed pieces, one ``recvmsg`` with the kernel's timestamp, no :class:`can.Message`.

A datagram of any content is counted and dropped, never fatal: not msgpack, not a map, a map
without the keys, an ID or payload of the wrong type or size (``bad_datagrams``). Axis n uses
port ``port + n`` unless ``port_per_axis`` is off, so that each node receives its own axis's
frames only (python-can peers of axis n open the group with ``port=43113 + n``).
"""

from __future__ import annotations

import socket
import struct
import time
from collections.abc import Iterable
from typing import Any

import msgpack

from drive_hil.errors import BusSpecError
from drive_hil.wire.frames import (
    FLAG_ERROR,
    FLAG_EXTENDED,
    FLAG_FD,
    FLAG_REMOTE,
    SO_TIMESTAMPNS,
    Frame,
    SocketReceiver,
    kernel_timestamp,
    large_receive_buffer,
)

DEFAULT_PORT = 43113  # python-can's udp_multicast default
#: how long a sent datagram waits for its loopback echo, and how many may wait
ECHO_WINDOW_S = 30.0
ECHO_CAP = 65536


def _key(name: str) -> bytes:
    return msgpack.packb(name, use_bin_type=True)


# python-can's pack_message, key by key, with the constant parts precomputed
_HEAD = b"\x8b" + _key("timestamp") + b"\xcb"
_ID = _key("arbitration_id")
_FLAGS_STD = (_key("is_extended_id") + b"\xc2" + _key("is_remote_frame") + b"\xc2"
              + _key("is_error_frame") + b"\xc2" + _key("channel") + b"\xc0" + _key("dlc"))
_DATA = _key("data") + b"\xc4"
_TAIL_CLASSIC = (_key("is_fd") + b"\xc2" + _key("bitrate_switch") + b"\xc2"
                 + _key("error_state_indicator") + b"\xc2")
_TAIL_FD = (_key("is_fd") + b"\xc3" + _key("bitrate_switch") + b"\xc3"
            + _key("error_state_indicator") + b"\xc2")
_DOUBLE = struct.Struct(">d")


def pack_frame(can_id: int, data: bytes, timestamp: float, fd: bool = False) -> bytes:
    """The datagram python-can's ``pack_message`` makes for this standard-ID frame."""
    n = len(data)
    return b"".join((_HEAD, _DOUBLE.pack(timestamp), _ID, msgpack.packb(can_id), _FLAGS_STD,
                     msgpack.packb(n), _DATA, bytes((n,)), data,
                     _TAIL_FD if fd else _TAIL_CLASSIC))


_P_ID = len(_HEAD) + 8
_P_FLAGS = _P_ID + len(_ID)
_N_FLAGS, _N_DATA = len(_FLAGS_STD), len(_DATA)


def _unpack_standard(d: bytes, timestamp: float) -> Frame | None:
    """The common case without msgpack: a standard-ID data frame laid out byte for byte as
    python-can (and :func:`pack_frame`) write it. None when the layout differs (then the
    general decoder decides)."""
    if not d.startswith(_HEAD) or d[_P_ID:_P_FLAGS] != _ID:
        return None
    pos = _P_FLAGS
    b = d[pos]
    if b < 0x80:
        can_id, pos = b, pos + 1
    elif b == 0xCD:
        can_id, pos = (d[pos + 1] << 8) | d[pos + 2], pos + 3
    elif b == 0xCC:
        can_id, pos = d[pos + 1], pos + 2
    else:
        return None
    if can_id > 0x7FF or d[pos:pos + _N_FLAGS] != _FLAGS_STD:
        return None
    pos += _N_FLAGS
    dlc = d[pos]
    pos += 1
    if d[pos:pos + _N_DATA] != _DATA:
        return None
    pos += _N_DATA
    n = d[pos]
    data = d[pos + 1:pos + 1 + n]
    tail = d[pos + 1 + n:]
    if dlc != n or len(data) != n:
        return None
    if tail == _TAIL_CLASSIC and n <= 8:
        return timestamp, can_id, data, 0
    if tail == _TAIL_FD and n <= 64:
        return timestamp, can_id, data, FLAG_FD
    return None


def unpack_frame(datagram: bytes, timestamp: float) -> Frame | None:
    """A frame from a python-can datagram, or None for anything that is not one."""
    frame = _unpack_standard(datagram, timestamp)
    if frame is not None:
        return frame
    try:
        d = msgpack.unpackb(datagram, raw=False)
    except Exception:  # msgpack raises several types for garbage
        return None
    if not isinstance(d, dict):
        return None
    can_id, data = d.get("arbitration_id"), d.get("data")
    if type(can_id) is not int or not isinstance(data, bytes | bytearray):
        return None
    ext, fd = d.get("is_extended_id"), d.get("is_fd", False)
    if not isinstance(ext, bool) or not isinstance(fd, bool):
        return None
    if not 0 <= can_id < (1 << (29 if ext else 11)) or len(data) > (64 if fd else 8):
        return None
    flags = ((FLAG_EXTENDED if ext else 0) | (FLAG_FD if fd else 0)
             | (FLAG_REMOTE if d.get("is_remote_frame") is True else 0)
             | (FLAG_ERROR if d.get("is_error_frame") is True else 0))
    return timestamp, can_id, bytes(data), flags


class McastLink:
    """A frame link on one multicast group and port (IPv4)."""

    #: its own datagrams are dropped here, before decoding (frames.returns_own_frames)
    returns_own_frames = False

    def __init__(self, group: str, port: int = DEFAULT_PORT, hop_limit: int = 1,
                 fd: bool = False, busy_poll_s: float = 0.0) -> None:
        self.group, self.port, self.fd = group, port, fd
        self.busy_poll_s = busy_poll_s
        self.bad_datagrams = 0
        self.own_echoes = 0
        # the kernel loops every datagram back to every member, the sender too, in send order:
        # the ones sent and not yet seen again, byte for byte (each carries its own timestamp),
        # are dropped before decoding; an echo retires every older entry (lost on the way)
        self._sent: dict[bytes, float] = {}
        self._ids: frozenset[int] | None = None
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL,
                            struct.pack("@I", hop_limit))
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
            sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
            large_receive_buffer(sock)
            sock.bind(("", port))
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP,
                            socket.inet_aton(group) + struct.pack("@I", socket.INADDR_ANY))
            sock.setblocking(False)
        except OSError as exc:
            sock.close()
            raise BusSpecError(f"cannot open udp_multicast {group} port {port}: {exc}") from exc
        self.sock = sock
        self._dest = (group, port)
        self._rx = SocketReceiver(sock, 4096, busy_poll_s)

    def fileno(self) -> int:
        return self.sock.fileno()

    def send(self, can_id: int, data: bytes) -> None:
        now = time.time()
        datagram = pack_frame(can_id, data, now, self.fd and len(data) > 8)
        sent = self._sent
        sent[datagram] = now
        # bounded by time (a node stalled for seconds sends nothing meanwhile) and memory
        while sent and (len(sent) > ECHO_CAP or now - next(iter(sent.values())) > ECHO_WINDOW_S):
            del sent[next(iter(sent))]
        self.sock.sendto(datagram, self._dest)

    def _own_echo(self, datagram: bytes) -> bool:
        sent = self._sent
        if datagram not in sent:
            return False
        while True:  # in send order: this one and the older ones are done with
            key = next(iter(sent))
            del sent[key]
            if key == datagram:
                return True

    def recv(self, timeout: float | None) -> Frame | None:
        rx = self._rx
        rx.start(timeout)
        while (got := rx.next()) is not None:
            datagram, anc = got
            if self._own_echo(datagram):
                self.own_echoes += 1
                continue
            frame = unpack_frame(datagram, kernel_timestamp(anc))
            if frame is None:
                self.bad_datagrams += 1
            elif self._ids is None or (frame[1] in self._ids and not frame[3] & FLAG_EXTENDED):
                return frame
        return None

    def set_filters(self, frame_ids: Iterable[int]) -> None:
        self._ids = frozenset(frame_ids)

    def stats(self) -> dict[str, Any]:
        return {"bad_datagrams": self.bad_datagrams, "own_echoes": self.own_echoes}

    def close(self) -> None:
        self.sock.close()
