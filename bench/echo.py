"""Bare python-can echo between two processes: the transport's own round-trip rate.

``python -m bench.echo server SPEC`` answers every frame with ID 0x210 by a frame with ID
0x100; ``client SPEC N [K]`` sends N rounds of K frames (K - 1 frames 0x200, then one 0x210:
K = 2 is the lockstep protocol's own frame count), each round after the previous answer, and
prints the round trips per second. No codec, no E2E, no plant: the baseline the lockstep loop
is compared with. ``raw-server GROUP PORT`` / ``raw-client GROUP PORT N``: the same 1:1 echo
with the plain socket module (no python-can), the floor under python-can's per-message path.
"""

from __future__ import annotations

import json
import socket
import sys
import time

import can

from drive_hil.wire.bus import open_bus


def server(spec: str) -> None:
    bus = open_bus(spec)
    try:
        while True:
            msg = bus.recv(timeout=5.0)
            if msg is None:
                return
            if msg.arbitration_id == 0x210:
                bus.send(can.Message(arbitration_id=0x100, data=msg.data, is_extended_id=False))
            elif msg.arbitration_id == 0x7FF:
                return
    finally:
        bus.shutdown()


def client(spec: str, n: int, k: int = 1) -> dict[str, float]:
    bus = open_bus(spec)
    try:
        payload = bytes(8)
        # wait until the server answers
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline:
            bus.send(can.Message(arbitration_id=0x210, data=payload, is_extended_id=False))
            if _answer(bus, 0.05):
                break
        else:
            raise SystemExit("echo server did not answer")
        t0 = time.perf_counter()
        for _ in range(n):
            for _ in range(k - 1):
                bus.send(can.Message(arbitration_id=0x200, data=payload, is_extended_id=False))
            bus.send(can.Message(arbitration_id=0x210, data=payload, is_extended_id=False))
            if not _answer(bus, 1.0):
                raise SystemExit("echo lost a frame")
        dt = time.perf_counter() - t0
        bus.send(can.Message(arbitration_id=0x7FF, data=payload, is_extended_id=False))
        return {"round_trips": n, "seconds": dt, "per_s": n / dt}
    finally:
        bus.shutdown()


def _answer(bus: can.BusABC, timeout: float) -> bool:
    end = time.monotonic() + timeout
    while (left := end - time.monotonic()) > 0:
        m = bus.recv(timeout=left)
        if m is not None and m.arbitration_id == 0x100:
            return True
    return False


def _raw_socket(group: str, port: int) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
    s.bind(("", port))
    s.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP,
                 socket.inet_aton(group) + socket.inet_aton("0.0.0.0"))
    s.settimeout(5.0)
    return s


def raw_server(group: str, port: int) -> None:
    """The plain-socket floor: the same echo with the socket module and no python-can."""
    s = _raw_socket(group, port)
    dest = (group, port)
    try:
        while True:
            data = s.recv(64)
            if data[:1] == b"\x01":
                s.sendto(b"\x02" + data[1:], dest)
            elif data[:1] == b"\x09":
                return
    except TimeoutError:
        return
    finally:
        s.close()


def raw_client(group: str, port: int, n: int) -> dict[str, float]:
    s = _raw_socket(group, port)
    dest = (group, port)
    ping = b"\x01" + bytes(15)
    try:
        s.settimeout(0.05)
        for _ in range(200):
            s.sendto(ping, dest)
            try:
                while s.recv(64)[:1] != b"\x02":
                    pass
                break
            except TimeoutError:
                continue
        else:
            raise SystemExit("raw echo server did not answer")
        s.settimeout(1.0)
        t0 = time.perf_counter()
        for _ in range(n):
            s.sendto(ping, dest)
            while s.recv(64)[:1] != b"\x02":
                pass
        dt = time.perf_counter() - t0
        s.sendto(b"\x09" + bytes(15), dest)
        return {"round_trips": n, "seconds": dt, "per_s": n / dt}
    finally:
        s.close()


if __name__ == "__main__":
    if sys.argv[1] == "raw-server":
        raw_server(sys.argv[2], int(sys.argv[3]))
    elif sys.argv[1] == "raw-client":
        print(json.dumps(raw_client(sys.argv[2], int(sys.argv[3]), int(sys.argv[4]))))
    elif sys.argv[1] == "server":
        server(sys.argv[2])
    else:
        k = int(sys.argv[4]) if len(sys.argv) > 4 else 1
        print(json.dumps(client(sys.argv[2], int(sys.argv[3]), k)))
