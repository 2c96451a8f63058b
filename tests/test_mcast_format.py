"""The lean multicast link's datagrams are python-can's, byte for byte, both ways."""

from __future__ import annotations

import can
import msgpack
from can.interfaces.udp_multicast.utils import pack_message
from hypothesis import given
from hypothesis import strategies as st

from drive_hil.wire.frames import FLAG_EXTENDED, FLAG_FD
from drive_hil.wire.mcast import pack_frame, unpack_frame


@given(st.integers(0, 0x7FF), st.binary(max_size=8), st.floats(0, 2e9))
def test_classic_frames_are_python_cans_datagrams(can_id: int, data: bytes, ts: float) -> None:
    msg = can.Message(timestamp=ts, arbitration_id=can_id, data=data, is_extended_id=False)
    datagram = pack_frame(can_id, data, ts)
    assert datagram == pack_message(msg)
    assert unpack_frame(datagram, 5.0) == (5.0, can_id, data, 0)


@given(st.integers(0, 0x7FF), st.sampled_from([12, 16, 20, 24, 32, 48, 64]))
def test_fd_frames_round_trip(can_id: int, n: int) -> None:
    data = bytes(range(n))
    msg = can.Message(timestamp=1.0, arbitration_id=can_id, data=data, is_extended_id=False,
                      is_fd=True, bitrate_switch=True)
    datagram = pack_frame(can_id, data, 1.0, fd=True)
    assert datagram == pack_message(msg)
    assert unpack_frame(datagram, 2.0) == (2.0, can_id, data, FLAG_FD)


def test_other_layouts_go_through_msgpack_and_garbage_is_none() -> None:
    ext = can.Message(arbitration_id=0x1ABCDEF, data=b"\x01\x02", is_extended_id=True)
    assert unpack_frame(pack_message(ext), 1.0) == (1.0, 0x1ABCDEF, b"\x01\x02", FLAG_EXTENDED)
    reordered = msgpack.packb({"data": b"\x07", "arbitration_id": 5, "is_extended_id": False})
    assert unpack_frame(reordered, 1.0) == (1.0, 5, b"\x07", 0)
    for bad in (b"", b"\xff", msgpack.packb([1, 2]), msgpack.packb({"arbitration_id": "x"}),
                msgpack.packb({"arbitration_id": 0x800, "data": b"", "is_extended_id": False}),
                msgpack.packb({"arbitration_id": 1, "data": bytes(9), "is_extended_id": False}),
                pack_frame(0x100, bytes(8), 1.0)[:-3]):
        assert unpack_frame(bad, 1.0) is None, bad
