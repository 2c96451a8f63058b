"""Private network namespaces for udp_multicast runs.

``drive-hil run`` on udp_multicast re-executes itself inside a fresh network namespace whose
only interface is loopback, with the multicast range routed to it, so no frame can leave the
machine. Root uses ``unshare -n``; other users ``unshare -rn`` (a user namespace maps them
to root inside it).
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess

from drive_hil.errors import LeakRefused

ENV_MARK = "DRIVE_HIL_IN_NETNS"
SETUP = 'ip link set lo up && ip route add 224.0.0.0/4 dev lo && exec "$@"'


def unshare_argv() -> list[str]:
    """The argv prefix that runs a command inside a new, loopback-only network namespace."""
    unshare, ip = shutil.which("unshare"), shutil.which("ip")
    if not unshare or not ip:
        missing = " and ".join(n for n, p in (("unshare", unshare), ("ip", ip)) if not p)
        raise LeakRefused(
            f"cannot make a private network namespace: {missing} not found "
            "(Debian: apt-get install util-linux iproute2); or pass --lan"
        )
    flags = "-n" if os.geteuid() == 0 else "-rn"
    return [unshare, flags, "--", "sh", "-c", SETUP, "drive-hil-netns"]


def probe() -> None:
    """Raise :class:`LeakRefused` with the reason when no namespace can be made here."""
    argv = [*unshare_argv(), "true"]
    try:
        r = subprocess.run(argv, capture_output=True, text=True, timeout=20)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise LeakRefused(f"cannot make a private network namespace: {exc}") from exc
    if r.returncode != 0:
        why = (r.stderr or r.stdout).strip().splitlines()
        raise LeakRefused(
            "cannot make a private network namespace ("
            + (why[-1] if why else f"exit {r.returncode}")
            + "); udp_multicast refused. Use socketcan, or pass --lan to send on the network."
        )


def available() -> bool:
    try:
        probe()
    except LeakRefused:
        return False
    return True


# ------------------------------------------------------------- named namespaces (live view)
NAMED_SETUP = 'ip link set lo up && ip route replace 224.0.0.0/4 dev lo && exec "$@"'
_NAME = re.compile(r"^[A-Za-z0-9_.-]{1,32}$")


def _ip(*args: str) -> subprocess.CompletedProcess[str]:
    ip = shutil.which("ip")
    if not ip:
        raise LeakRefused("a named network namespace needs ip (Debian: apt-get install "
                          "iproute2)")
    return subprocess.run([ip, *args], capture_output=True, text=True, timeout=20)


def named_exists(name: str) -> bool:
    return os.path.exists(f"/run/netns/{name}")


def create_named(name: str) -> bool:
    """Make the named namespace ``name`` (``ip netns add``) unless it exists; True when this
    call made it (and should remove it). Others join it with ``ip netns exec NAME CMD``."""
    if not _NAME.match(name):
        raise LeakRefused(f"--netns {name!r}: a name of letters, digits, '.', '_' or '-'")
    if named_exists(name):
        return False
    r = _ip("netns", "add", name)
    if r.returncode != 0:
        why = (r.stderr or r.stdout).strip() or f"exit {r.returncode}"
        raise LeakRefused(f"--netns {name}: cannot make it: {why} (it needs root)")
    return True


def delete_named(name: str) -> None:
    _ip("netns", "delete", name)


def named_argv(name: str) -> list[str]:
    """The argv prefix that runs a command inside the named namespace, loopback up and the
    multicast route on it (only loopback: no frame leaves the machine)."""
    ip = shutil.which("ip") or "ip"
    return [ip, "netns", "exec", name, "sh", "-c", NAMED_SETUP, "drive-hil-netns"]
