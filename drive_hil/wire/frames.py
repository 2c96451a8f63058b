"""The frame path below both nodes: bytes in, bytes out, one interface.

A node sends ``(can_id, data)`` and receives :data:`Frame` tuples ``(timestamp_s, can_id, data,
flags)``; it never builds a :class:`can.Message`. :class:`BusLink` carries frames over any
python-can bus (``can.BusABC``: configuration, every interface, logging stay python-can's).
"""

from __future__ import annotations

import contextlib
import select
import socket
import struct
import sys
import time
from collections.abc import Collection, Iterable
from typing import TYPE_CHECKING, Any, Protocol, cast

if TYPE_CHECKING:  # python-can only where a python-can bus is used: not in a node process
    import can

__all__ = ["FLAG_ERROR", "FLAG_EXTENDED", "FLAG_FD", "FLAG_REMOTE", "BusLink", "Frame",
           "FrameLink", "SentFrames", "SocketReceiver", "as_link", "frame_of", "heard",
           "returns_own_frames"]

#: (timestamp [s], CAN ID, payload, flags)
Frame = tuple[float, int, bytes, int]

FLAG_EXTENDED = 1
FLAG_REMOTE = 2
FLAG_ERROR = 4
FLAG_FD = 8
#: a frame a node can take as one of its own protocol's (flags that make it foreign)
FOREIGN = FLAG_EXTENDED | FLAG_REMOTE | FLAG_ERROR | FLAG_FD


class FrameLink(Protocol):
    """What a node needs of a transport."""

    def send(self, can_id: int, data: bytes) -> None: ...

    def recv(self, timeout: float | None) -> Frame | None:
        """The next frame, or None when ``timeout`` seconds passed without one."""
        ...

    def set_filters(self, frame_ids: Iterable[int]) -> None:
        """Receive only these standard IDs (where the transport can)."""
        ...

    def stats(self) -> dict[str, int]:
        """What the link dropped that was not a frame (garbage datagrams, undecodable)."""
        ...

    def close(self) -> None: ...


def returns_own_frames(link: Any) -> bool:
    """Whether a node's own frames can come back through ``link`` (python-can's
    udp_multicast loops them back): a node then tells them from another sender's by what it
    sent (:class:`SentFrames`). A lean link never returns them (it drops its own datagrams
    byte for byte; a raw CAN socket does not receive its own frames), so that every frame
    with a node's IDs is another sender's, even one identical to a frame it sent (two runs of
    one lockstep scenario in step)."""
    return bool(getattr(link, "returns_own_frames", True))


def receive_filters(frame_ids: Iterable[int]) -> list[can.typechecking.CanFilter]:
    """python-can filters passing exactly these standard IDs."""
    return [{"can_id": fid, "can_mask": 0x7FF, "extended": False}
            for fid in sorted(set(frame_ids))]


class BusLink:
    """A :class:`FrameLink` over any python-can bus. What the interface cannot decode (its
    ``recv`` raises, e.g. udp_multicast on a datagram that is not msgpack) is counted in
    ``bad_frames`` and skipped, never fatal."""

    def __init__(self, bus: can.BusABC, fd: bool = False) -> None:
        import can  # a python-can bus is given: python-can is loaded already

        self._message = can.Message
        self._operation_error = can.CanOperationError
        self.bus = bus
        self.fd = fd
        self.bad_frames = 0

    def send(self, can_id: int, data: bytes) -> None:
        fd = self.fd and len(data) > 8
        self.bus.send(self._message(arbitration_id=can_id, data=data, is_extended_id=False,
                                    is_fd=fd, bitrate_switch=fd))

    def recv(self, timeout: float | None) -> Frame | None:
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            try:
                msg = self.bus.recv(timeout=timeout)
            except self._operation_error:
                self.bad_frames += 1
                if deadline is not None:
                    timeout = max(0.0, deadline - time.monotonic())
                continue
            return None if msg is None else frame_of(msg)

    def set_filters(self, frame_ids: Iterable[int]) -> None:
        self.bus.set_filters(receive_filters(frame_ids))

    def stats(self) -> dict[str, int]:
        return {"bad_frames": self.bad_frames}

    def close(self) -> None:
        self.bus.shutdown()


#: the kernel's receive timestamp of a datagram or CAN frame (wall clock, ns resolution)
SO_TIMESTAMPNS = 35
_TIMESPEC = struct.Struct("@ll")
ANCILLARY_SIZE = socket.CMSG_SPACE(_TIMESPEC.size)


def kernel_timestamp(ancillary: list[tuple[int, int, bytes]]) -> float:
    """The SO_TIMESTAMPNS stamp among a recvmsg's ancillary data, else the time now."""
    for level, kind, payload in ancillary:
        if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(payload) >= 16:
            sec, ns = _TIMESPEC.unpack_from(payload)
            return float(sec + ns * 1e-9)
    return time.time()


RECEIVE_BUFFER = 8 << 20
SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)  # Linux


def large_receive_buffer(sock: socket.socket) -> None:
    """A receive buffer that holds seconds of frames: a node the host stops for tens of
    milliseconds must find its frames queued, not dropped by the kernel (the default 208 KiB
    hold about 270 datagrams). SO_RCVBUFFORCE passes the system limit where permitted."""
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, RECEIVE_BUFFER)
    except OSError:
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER)


class SocketReceiver:
    """Receiving from a non-blocking socket within a timeout, for the lean links: a busy-poll
    for up to ``busy_poll_s`` (no wake-up latency), then ``select`` (microsecond timeout; poll
    rounds up to whole milliseconds, which would make a 10 kHz tick a 1 kHz one)."""

    __slots__ = ("_rd", "busy_poll_s", "deadline", "size", "sock", "spin_until", "tried")

    def __init__(self, sock: socket.socket, size: int, busy_poll_s: float = 0.0) -> None:
        self.sock, self.size, self.busy_poll_s = sock, size, busy_poll_s
        self._rd = (sock,)
        self.deadline: float | None = None
        self.spin_until = 0.0
        self.tried = False

    def start(self, timeout: float | None) -> None:
        now = time.monotonic()
        self.deadline = None if timeout is None else now + timeout
        self.spin_until = now + (self.busy_poll_s if timeout is None
                                 else min(timeout, self.busy_poll_s))
        self.tried = False

    def next(self) -> tuple[bytes, list[tuple[int, int, bytes]]] | None:
        """The next datagram or frame and its ancillary data; None once the timeout passed
        (a call after the deadline still takes what is waiting the first time)."""
        if self.tried and self.deadline is not None and time.monotonic() >= self.deadline:
            return None
        self.tried = True
        while True:
            try:
                data, anc, _, _ = self.sock.recvmsg(self.size, ANCILLARY_SIZE)
                return data, anc
            except BlockingIOError:
                if time.monotonic() < self.spin_until:
                    continue
                wait = (None if self.deadline is None
                        else max(0.0, self.deadline - time.monotonic()))
                if wait == 0.0 or not select.select(self._rd, (), (), wait)[0]:
                    return None
            except InterruptedError:
                continue


def heard(link: FrameLink, frame_ids: Collection[int], window_s: float) -> bool:
    """Whether a standard frame with one of ``frame_ids`` comes within ``window_s`` (listen
    before talk: call it before this node sent anything, so that nothing heard is its own).
    What queued while this process waited for the CPU is read too, after the window."""
    ids = frozenset(frame_ids)
    deadline = time.monotonic() + window_s
    while (left := deadline - time.monotonic()) > 0:
        frame = link.recv(left)
        if frame is not None and frame[1] in ids and not frame[3] & FOREIGN:
            return True
    while (frame := link.recv(0.0)) is not None:  # the window is over: only what is queued
        if frame[1] in ids and not frame[3] & FOREIGN:
            return True
    return False


def frame_of(msg: can.Message) -> Frame:
    """A python-can message as a :data:`Frame`."""
    flags = ((FLAG_EXTENDED if msg.is_extended_id else 0)
             | (FLAG_REMOTE if msg.is_remote_frame else 0)
             | (FLAG_ERROR if msg.is_error_frame else 0) | (FLAG_FD if msg.is_fd else 0))
    return msg.timestamp, msg.arbitration_id, bytes(msg.data), flags


def as_link(bus: can.BusABC | FrameLink, fd: bool = False) -> FrameLink:
    """A python-can bus wrapped in a :class:`BusLink` (``fd``: frames longer than 8 bytes
    go out as CAN FD frames with bit rate switching); a frame link as it is."""
    can = sys.modules.get("can")  # not loaded: nothing here can be a python-can bus
    if can is not None and isinstance(bus, can.BusABC):
        return BusLink(bus, fd=fd)
    return cast("FrameLink", bus)


class SentFrames:
    """The frames a node sent and has not seen come back, to tell its own frames looped back
    (udp_multicast echoes every datagram to every local member, in send order) from frames with
    its IDs that another node sent: a second emulator or controller on the same axis. Bounded
    by time, not by count (a loaded host delays the echoes, it does not reorder them): an echo
    retires every older entry, and an entry older than ``window_s`` goes."""

    __slots__ = ("_counts", "_order", "window_s")

    def __init__(self, window_s: float = 30.0) -> None:
        from collections import deque

        self.window_s = window_s
        self._order: Any = deque()
        self._counts: dict[tuple[int, bytes], int] = {}

    def _drop_oldest(self) -> None:
        _, old = self._order.popleft()
        n = self._counts[old] - 1
        if n:
            self._counts[old] = n
        else:
            del self._counts[old]

    def add(self, can_id: int, data: bytes) -> None:
        now = time.monotonic()
        order = self._order
        while order and (now - order[0][0] > self.window_s or len(order) >= 1 << 17):
            self._drop_oldest()
        key = (can_id, data)
        order.append((now, key))
        self._counts[key] = self._counts.get(key, 0) + 1

    def sent(self, can_id: int, data: bytes) -> bool:
        key = (can_id, data)
        if key not in self._counts:
            return False
        while self._order:  # in send order: this one and the older ones are done with
            _, old = self._order[0]
            self._drop_oldest()
            if old == key:
                break
        return True
