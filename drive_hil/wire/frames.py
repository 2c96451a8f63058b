"""The frame path below both nodes: bytes in, bytes out, one interface.

A node sends ``(can_id, data)`` and receives :data:`Frame` tuples ``(timestamp_s, can_id, data,
flags)``; it never builds a :class:`can.Message`. :class:`BusLink` carries frames over any
python-can bus (``can.BusABC``: configuration, every interface, logging stay python-can's).
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Protocol

import can

__all__ = ["FLAG_ERROR", "FLAG_EXTENDED", "FLAG_FD", "FLAG_REMOTE", "BusLink", "Frame",
           "FrameLink", "as_link", "frame_of"]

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


def receive_filters(frame_ids: Iterable[int]) -> list[can.typechecking.CanFilter]:
    """python-can filters passing exactly these standard IDs."""
    return [{"can_id": fid, "can_mask": 0x7FF, "extended": False}
            for fid in sorted(set(frame_ids))]


class BusLink:
    """A :class:`FrameLink` over any python-can bus."""

    def __init__(self, bus: can.BusABC) -> None:
        self.bus = bus

    def send(self, can_id: int, data: bytes) -> None:
        self.bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))

    def recv(self, timeout: float | None) -> Frame | None:
        msg = self.bus.recv(timeout=timeout)
        return None if msg is None else frame_of(msg)

    def set_filters(self, frame_ids: Iterable[int]) -> None:
        self.bus.set_filters(receive_filters(frame_ids))


def frame_of(msg: can.Message) -> Frame:
    """A python-can message as a :data:`Frame`."""
    flags = ((FLAG_EXTENDED if msg.is_extended_id else 0)
             | (FLAG_REMOTE if msg.is_remote_frame else 0)
             | (FLAG_ERROR if msg.is_error_frame else 0) | (FLAG_FD if msg.is_fd else 0))
    return msg.timestamp, msg.arbitration_id, bytes(msg.data), flags


def as_link(bus: can.BusABC | FrameLink) -> FrameLink:
    """A python-can bus wrapped in a :class:`BusLink`; a frame link as it is."""
    return BusLink(bus) if isinstance(bus, can.BusABC) else bus
