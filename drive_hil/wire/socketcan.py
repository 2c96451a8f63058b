"""A lean frame link on raw SocketCAN (the ``socket`` module's AF_CAN, Linux).

Classic and FD frames (``CAN_RAW_FD_FRAMES``), kernel filters (``CAN_RAW_FILTER``: other axes'
frames never reach Python), kernel receive timestamps (``SO_TIMESTAMPNS``), no own echoes
(``CAN_RAW_RECV_OWN_MSGS`` stays off: other sockets on the host still see our frames).
"""

from __future__ import annotations

import errno
import select
import socket
import struct
import time
from collections.abc import Iterable
from typing import Any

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

CAN_EFF_FLAG = 0x80000000
CAN_RTR_FLAG = 0x40000000
CAN_ERR_FLAG = 0x20000000
CAN_EFF_MASK = 0x1FFFFFFF
CANFD_BRS = 0x01
_CLASSIC = struct.Struct("=IB3x8s")  # struct can_frame, 16 bytes
_FD = struct.Struct("=IBB2x64s")  # struct canfd_frame, 72 bytes


class SocketcanLink:
    """A frame link on one SocketCAN interface (vcan0, can0, ...)."""

    #: a raw CAN socket does not receive its own frames (frames.returns_own_frames)
    returns_own_frames = False

    def __init__(self, channel: str, fd: bool = False, busy_poll_s: float = 0.0) -> None:
        self.busy_poll_s = busy_poll_s
        if not hasattr(socket, "AF_CAN"):
            raise BusSpecError("this Python has no AF_CAN (SocketCAN needs Linux)")
        try:
            sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
        except OSError as exc:
            raise BusSpecError(f"cannot open a CAN_RAW socket: {exc}") from exc
        try:
            if fd:
                sock.setsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_FD_FRAMES, 1)
            sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
            large_receive_buffer(sock)
            sock.bind((channel,))
            sock.setblocking(False)
        except OSError as exc:
            sock.close()
            raise BusSpecError(f"cannot open socketcan {channel}: {exc}") from exc
        self.channel, self.fd, self.sock = channel, fd, sock
        self.bad_frames = 0
        self._rx = SocketReceiver(sock, _FD.size, busy_poll_s)

    def fileno(self) -> int:
        return self.sock.fileno()

    def send(self, can_id: int, data: bytes) -> None:
        n = len(data)
        frame = (_FD.pack(can_id, n, CANFD_BRS, data) if n > 8
                 else _CLASSIC.pack(can_id, n, data))
        deadline = time.monotonic() + 0.05
        while True:
            try:
                self.sock.send(frame)
                return
            except BlockingIOError:
                pass
            except OSError as exc:
                if exc.errno != errno.ENOBUFS:  # a full transmit queue drains: wait for it
                    raise
            if time.monotonic() > deadline:
                raise OSError(errno.ENOBUFS, f"{self.channel}: transmit queue stays full")
            self._poll_out()

    def _poll_out(self) -> None:
        p = select.poll()
        p.register(self.sock, select.POLLOUT)
        p.poll(1)

    def recv(self, timeout: float | None) -> Frame | None:
        rx = self._rx
        rx.start(timeout)
        while (got := rx.next()) is not None:
            raw, anc = got
            if len(raw) == _CLASSIC.size:
                can_id, n, data = _CLASSIC.unpack(raw)
                flags = 0
            elif len(raw) == _FD.size:
                can_id, n, _, data = _FD.unpack(raw)
                flags = FLAG_FD
            else:
                self.bad_frames += 1
                continue
            if can_id & CAN_EFF_FLAG:
                flags |= FLAG_EXTENDED
            if can_id & CAN_RTR_FLAG:
                flags |= FLAG_REMOTE
            if can_id & CAN_ERR_FLAG:
                flags |= FLAG_ERROR
            return kernel_timestamp(anc), can_id & CAN_EFF_MASK, data[:n], flags
        return None

    def set_filters(self, frame_ids: Iterable[int]) -> None:
        ids = sorted(set(frame_ids))
        # a standard-ID filter: id and mask with the EFF and RTR bits, so neither passes
        mask = 0x7FF | CAN_EFF_FLAG | CAN_RTR_FLAG
        packed = b"".join(struct.pack("=II", fid, mask) for fid in ids)
        self.sock.setsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_FILTER, packed)

    def stats(self) -> dict[str, Any]:
        return {"bad_frames": self.bad_frames}

    def close(self) -> None:
        self.sock.close()
