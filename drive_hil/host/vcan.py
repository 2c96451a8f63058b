"""``drive-hil vcan up|down``: a virtual SocketCAN interface on Linux."""

from __future__ import annotations

import os
import re
import shutil
import subprocess

from drive_hil.errors import HilError
from drive_hil.wire.bus import socketcan_up

NAME = re.compile(r"^[A-Za-z0-9_.-]{1,15}$")


def _run(cmd: list[str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run(cmd, capture_output=True, text=True, timeout=30)


def _check(name: str) -> None:
    if not NAME.match(name):
        raise HilError(f"bad interface name {name!r}")
    if os.geteuid() != 0:
        raise HilError("creating or removing a CAN interface needs root (sudo drive-hil vcan ...)")
    if not shutil.which("ip"):
        raise HilError("the ip command is missing (Debian: apt-get install iproute2)")


def vcan_up(name: str = "vcan0", txqueuelen: int = 1000) -> None:
    _check(name)
    if not 1 <= txqueuelen <= 100_000:
        raise HilError("--txqueuelen must be within 1..100000")
    if socketcan_up(name):
        return
    r = _run(["modprobe", "vcan"]) if shutil.which("modprobe") else None
    if not os.path.isdir(f"/sys/class/net/{name}"):
        r2 = _run(["ip", "link", "add", "dev", name, "type", "vcan"])
        if r2.returncode != 0:
            why = (r2.stderr or "").strip() or (r.stderr.strip() if r else "")
            raise HilError(f"cannot create {name}: {why or 'no vcan support in this kernel'} "
                           "(without CAN in the kernel, use drive-hil vm)")
    # mtu 72: CAN FD frames (CANFD_MTU); the FD wire contract needs it
    for cmd in (["ip", "link", "set", name, "txqueuelen", str(txqueuelen)],
                ["ip", "link", "set", name, "mtu", "72"],
                ["ip", "link", "set", "up", name]):
        r3 = _run(cmd)
        if r3.returncode != 0:
            raise HilError(f"{' '.join(cmd)} failed: {r3.stderr.strip()}")


def vcan_down(name: str = "vcan0") -> None:
    _check(name)
    if not os.path.isdir(f"/sys/class/net/{name}"):
        return
    r = _run(["ip", "link", "delete", name])
    if r.returncode != 0:
        raise HilError(f"cannot remove {name}: {r.stderr.strip()}")
