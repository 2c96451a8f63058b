"""Transport contract, written once and run on every bus and every frame path:
``pytest tests/transport --bus SPEC``.

Default ``virtual`` (python-can's bus); tests/test_two_process.py runs this file on
udp_multicast inside a private namespace, and the VM test on socketcan:vcan0; there each test
runs on drive-hil's lean link and on python-can's bus (``link=python-can``).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from typing import Any

import can
import pytest

from drive_hil.wire.bus import open_bus, open_link
from drive_hil.wire.frames import FLAG_FD, Frame, FrameLink
from drive_hil.wire.protocol import Protocol

from ..helpers import run_nodes

LEAN = ("socketcan", "udp_multicast")


def pytest_generate_tests(metafunc: pytest.Metafunc) -> None:
    """Each frame-path implementation the bus has: drive-hil's lean link (raw AF_CAN, raw
    multicast) where there is one, and python-can's bus through BusABC. A bus without a lean
    link (virtual) gets no lean case at all: a test that can never run here is not collected."""
    if "link_kind" in metafunc.fixturenames:
        interface = str(metafunc.config.getoption("--bus")).partition(":")[0]
        metafunc.parametrize("link_kind", ["lean", "python-can"] if interface in LEAN
                             else ["python-can"])


@pytest.fixture
def link_spec(link_kind: str, bus_spec: str) -> str:
    return bus_spec if link_kind == "lean" else f"{bus_spec},link=python-can"


@pytest.fixture
def pair(link_spec: str) -> Iterator[tuple[FrameLink, FrameLink]]:
    a = open_link(link_spec)
    b = open_link(link_spec)
    _drain(a)
    _drain(b)
    try:
        yield a, b
    finally:
        a.close()
        b.close()


def _drain(link: FrameLink) -> None:
    while link.recv(0.01) is not None:
        pass


def _recv_from(link: FrameLink, ids: set[int], timeout: float = 2.0) -> Frame | None:
    """Next frame with one of ``ids`` (udp_multicast also loops back a link's own frames)."""
    end = time.monotonic() + timeout
    while (left := end - time.monotonic()) > 0:
        frame = link.recv(left)
        if frame is not None and frame[1] in ids:
            return frame
    return None


@pytest.mark.parametrize("axis", [0, 7])
def test_every_message_crosses_the_bus_intact(pair: tuple[FrameLink, FrameLink],
                                              axis: int) -> None:
    a, b = pair
    proto = Protocol(axis)
    for codec in proto.codecs.values():
        values = [codec.limits[n][1] for n in codec.payload_signals]
        data = codec.pack(7, *values)
        a.send(codec.frame_id, bytes(data))
        got = _recv_from(b, {codec.frame_id})
        assert got is not None, f"{codec.name} did not arrive"
        assert got[2] == bytes(data) and got[3] == 0
        assert abs(got[0] - time.time()) < 5.0  # a wall-clock timestamp
        status, decoded = codec.check(got[2])
        assert status == "ok" and decoded is not None


def test_fd_frames_cross_the_bus_intact(link_spec: str) -> None:
    """The FD wire contract: 20- and 12-byte CAN FD frames, delivered as FD frames."""
    a = open_link(link_spec, fd=True)
    b = open_link(link_spec, fd=True)
    try:
        _drain(b)
        proto = Protocol(0, frame_format="fd")
        for codec in proto.codecs.values():
            values = [codec.limits[n][1] for n in codec.payload_signals]
            data = codec.pack(3, *values)
            assert len(data) > 8
            a.send(codec.frame_id, bytes(data))
            got = _recv_from(b, {codec.frame_id})
            assert got is not None, f"{codec.name} did not arrive"
            assert got[2] == bytes(data) and got[3] & FLAG_FD, got
            assert codec.check(got[2])[0] == "ok"
    finally:
        a.close()
        b.close()


def test_a_burst_keeps_its_order(pair: tuple[FrameLink, FrameLink]) -> None:
    a, b = pair
    codec = Protocol(0).encoder
    for k in range(200):
        a.send(codec.frame_id, bytes(codec.pack(k % 15, k, 0.0, 0.0, 0)))
    seqs = []
    while len(seqs) < 200:
        m = _recv_from(b, {codec.frame_id})
        assert m is not None, f"only {len(seqs)} of 200 frames arrived"
        seqs.append(int(codec.unpack(m[2])[2]))
    assert seqs == list(range(200))


def test_receive_timeout_is_bounded(pair: tuple[FrameLink, FrameLink]) -> None:
    _, b = pair
    t0 = time.monotonic()
    assert _recv_from(b, {0x7FF}, timeout=0.2) is None
    assert time.monotonic() - t0 < 2.0


def _run_nodes(link_spec: str, overrides: list[str],
               intruder: Any = None) -> tuple[Any, Any]:
    _, e, c = run_nodes("pmsm_seed", overrides, link_spec, intruder,
                        bus=lambda spec: open_link(spec))
    return e, c


def test_lockstep_nodes_run_over_this_bus(link_spec: str) -> None:
    e, c = _run_nodes(link_spec, ["run.duration_s=0.05"])
    assert e.exit_reason == "finished" and c is not None and c.exit_reason == "finished"
    assert e.cycles == 500 and e.commands_used == 500 and e.commands_lost == 0
    assert c.samples >= 500
    assert e.rx_counters.rejected == 0


def _intruder(frames: list[tuple[int, bytes]], rounds: int = 5) -> Callable[[str], None]:
    """A third node that sends ``frames`` (ID, payload) ``rounds`` times, 5 ms apart."""

    def send(spec: str) -> None:
        # python-can's own bus: a foreign node, whatever frame path the nodes use
        bus = open_bus(spec.replace(",link=python-can", ""))
        try:
            time.sleep(0.05)
            for _ in range(rounds):
                for fid, data in frames:
                    bus.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))
                time.sleep(0.005)
        finally:
            bus.shutdown()

    return send


def _bad_crc_command() -> tuple[int, bytes]:
    cmd = Protocol(0).command
    bad = cmd.pack(0, 0, 1.0, 1.0, 1.0, 1)
    bad[5] ^= 0x40
    return cmd.frame_id, bytes(bad)


def test_bad_frames_are_counted_and_the_run_goes_on(link_spec: str) -> None:
    cmd = Protocol(0).command
    injected = {"unknown_id": 5, "wrong_length": 5, "wrong_crc": 5}
    intruder = _intruder([(0x555, b"\x01" * 8), (cmd.frame_id, b"\x00" * 5), _bad_crc_command()])
    e, c = _run_nodes(link_spec, ["run.duration_s=0.2"], intruder)
    assert e.exit_reason == "finished" and e.commands_lost == 0
    for reason, n in injected.items():
        assert getattr(e.rx_counters, reason) == n, reason
    assert e.e2e["VoltageCommand"]["WRONGCRC"] == injected["wrong_crc"]
    assert c is not None and c.rx_rejected["unknown_id"] == injected["unknown_id"]


def test_receive_filters_keep_other_frames_out_of_the_nodes(link_spec: str) -> None:
    """run.receive_filters: other axes' and unknown frames never reach the nodes (on
    socketcan the kernel drops them); frames on the node's own IDs still arrive and count."""
    other_axis = Protocol(3)
    intruder = _intruder([(0x555, b"\x01" * 8), (other_axis.command.frame_id, bytes(8)),
                          (other_axis.encoder.frame_id, bytes(8)), _bad_crc_command()])
    e, c = _run_nodes(link_spec, ["run.duration_s=0.2", "run.receive_filters=true"],
                      intruder)
    assert e.exit_reason == "finished" and e.commands_lost == 0
    assert e.rx_counters.unknown_id == 0 and e.rx_counters.other_axis == 0
    assert e.rx_counters.wrong_crc == 5  # its own ID: still seen, still counted
    assert c is not None and c.exit_reason == "finished"
    assert c.rx_rejected["unknown_id"] == 0 and c.rx_rejected["other_axis"] == 0
