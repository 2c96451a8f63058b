"""Bus specs, ``auto`` selection and the udp_multicast leak guard.

A bus is named by one string, ``INTERFACE:CHANNEL[,key=value...]``: ``socketcan:vcan0``,
``udp_multicast:239.74.163.2``, ``virtual:hil``, ``pcan:PCAN_USBBUS1,bitrate=500000``. Any
python-can interface works through it; the nodes only ever see a :class:`can.BusABC`.

udp_multicast carries CAN frames as UDP datagrams, which a normal route would take off this
machine. :func:`open_bus` refuses such a bus unless the route to the group goes through the
loopback interface (a private network namespace, see :mod:`drive_hil.host.netns`) or ``lan=True``.
"""

from __future__ import annotations

import importlib
import inspect
import ipaddress
import socket
import sys
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from drive_hil.errors import BusSpecError, LeakRefused, did_you_mean
from drive_hil.wire.frames import BusLink, FrameLink, receive_filters
from drive_hil.wire.mcast import DEFAULT_PORT as DEFAULT_MULTICAST_PORT
from drive_hil.wire.mcast import McastLink
from drive_hil.wire.socketcan import SocketcanLink

if TYPE_CHECKING:  # python-can only where a python-can bus is used: not in a node process
    import can

#: the interfaces drive-hil's own frame links carry (python-can's others go through it)
LEAN_INTERFACES = ("socketcan", "udp_multicast")


def _python_can_interfaces() -> frozenset[str]:
    import can

    return frozenset(can.VALID_INTERFACES)

__all__ = [
    "DEFAULT_MULTICAST_GROUP",
    "BusSpec",
    "check_multicast_confined",
    "open_bus",
    "open_link",
    "parse_spec",
    "receive_filters",
    "resolve_auto",
]

#: python-can's own default IPv4 group for udp_multicast, administratively scoped (239/8).
DEFAULT_MULTICAST_GROUP = "239.74.163.2"
DEFAULT_SOCKETCAN_CHANNEL = "vcan0"


@dataclass(frozen=True)
class BusSpec:
    interface: str
    channel: str
    options: dict[str, Any] = field(default_factory=dict)

    def __str__(self) -> str:
        opts = "".join(f",{k}={v}" for k, v in self.options.items())
        return f"{self.interface}:{self.channel}{opts}"

    @property
    def is_multicast(self) -> bool:
        return self.interface == "udp_multicast"


def _option_value(text: str) -> Any:
    for conv in (int, float):
        try:
            return conv(text)
        except ValueError:
            pass
    if text.lower() in ("true", "false"):
        return text.lower() == "true"
    return text


def parse_spec(spec: str) -> BusSpec:
    """Parse ``INTERFACE:CHANNEL[,key=value...]`` (``auto`` is resolved by :func:`resolve_auto`)."""
    spec = spec.strip()
    if spec == "auto":
        return resolve_auto()
    head, *opts = spec.split(",")
    interface, sep, channel = head.partition(":")
    if not sep or not interface or not channel:
        raise BusSpecError(
            f"bad bus spec {spec!r}: expected INTERFACE:CHANNEL, e.g. socketcan:vcan0, "
            f"udp_multicast:{DEFAULT_MULTICAST_GROUP}, virtual:hil, or 'auto'"
        )
    if interface not in LEAN_INTERFACES and interface not in _python_can_interfaces():
        raise BusSpecError(
            f"unknown python-can interface {interface!r} in {spec!r}; known: "
            + ", ".join(sorted(_python_can_interfaces()))
        )
    options: dict[str, Any] = {}
    for opt in opts:
        key, eq, value = opt.partition("=")
        if not eq or not key:
            raise BusSpecError(f"bad bus option {opt!r} in {spec!r}: expected key=value")
        options[key.strip()] = _option_value(value.strip())
    if interface == "udp_multicast":
        try:
            if not ipaddress.ip_address(channel).is_multicast:
                raise ValueError
        except ValueError:
            raise BusSpecError(
                f"udp_multicast needs a multicast group address, got {channel!r}"
            ) from None
    _check_options(interface, options, spec)
    return BusSpec(interface, channel, options)


def _check_options(interface: str, options: dict[str, Any], spec: str) -> None:
    """Every option is taken by what will open the bus: drive-hil's lean link (socketcan,
    udp_multicast) or python-can's interface; an option nobody reads is an error, not
    silently ignored."""
    if not options:
        return
    lean = interface in LEAN_INTERFACES and options.get("link") != "python-can"
    known = set(LINK_OPTIONS) if lean else (bus_options(interface) or set()) | set(LINK_OPTIONS)
    if not lean and bus_options(interface) is None:
        return  # the backend does not import here: python-can will judge
    unknown = sorted(set(options) - known)
    if unknown:
        taker = ("drive-hil's link (link=python-can passes options to python-can)" if lean
                 else f"python-can's {interface} interface")
        raise BusSpecError(f"unknown bus option {', '.join(unknown)} in {spec!r}: "
                           f"{did_you_mean(unknown[0], known)}"
                           f"{taker} takes {', '.join(sorted(known))}")


def socketcan_up(name: str) -> bool:
    """True where the Linux network interface ``name`` exists, is CAN and is up."""
    base = Path("/sys/class/net") / name
    try:
        if (base / "type").read_text().strip() != "280":  # ARPHRD_CAN
            return False
        flags = int((base / "flags").read_text().strip(), 16)
    except OSError:
        return False
    if not flags & 0x1:  # IFF_UP
        return False
    return hasattr(socket, "AF_CAN") and _af_can_supported()


def _af_can_supported() -> bool:
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError:
        return False
    s.close()
    return True


def resolve_auto() -> BusSpec:
    if socketcan_up(DEFAULT_SOCKETCAN_CHANNEL):
        return BusSpec("socketcan", DEFAULT_SOCKETCAN_CHANNEL)
    return BusSpec("udp_multicast", DEFAULT_MULTICAST_GROUP)


# ---------------------------------------------------------------- udp_multicast leak guard


def _ipv4_routes(proc_route: Path) -> list[tuple[int, int, str, int]]:
    """(destination, mask, device, metric) of the main IPv4 table of this network namespace."""
    routes: list[tuple[int, int, str, int]] = []
    try:
        lines = proc_route.read_text().splitlines()[1:]
    except OSError:
        return routes
    for line in lines:
        f = line.split()
        if len(f) < 8:
            continue
        # the kernel prints the network-order address as a native-endian u32
        dest = int.from_bytes(int(f[1], 16).to_bytes(4, sys.byteorder), "big")
        mask = int.from_bytes(int(f[7], 16).to_bytes(4, sys.byteorder), "big")
        routes.append((dest, mask, f[0], int(f[6])))
    return routes


def multicast_route_device(group: str, proc_net: Path = Path("/proc/self/net")) -> str | None:
    """The device the kernel would send to ``group`` through: longest prefix, then lowest metric.

    Read from ``/proc/self/net`` (per network namespace). None when no route matches, in which
    case the kernel cannot send at all.
    """
    addr = ipaddress.ip_address(group)
    if addr.version == 6:
        devs = _interfaces(proc_net)
        return "lo" if devs == {"lo"} else next(iter(sorted(devs - {"lo"})), None)
    target = int(addr)
    best: tuple[int, int, str] | None = None
    for dest, mask, dev, metric in _ipv4_routes(proc_net / "route"):
        if target & mask == dest:
            prefix = bin(mask).count("1")
            key = (prefix, -metric, dev)
            if best is None or key[:2] > best[:2]:
                best = key
    return best[2] if best else None


def _interfaces(proc_net: Path) -> set[str]:
    try:
        lines = (proc_net / "dev").read_text().splitlines()[2:]
    except OSError:
        return set()
    return {line.split(":", 1)[0].strip() for line in lines if ":" in line}


def check_multicast_confined(group: str, proc_net: Path = Path("/proc/self/net")) -> None:
    """Raise :class:`LeakRefused` unless datagrams to ``group`` can only reach loopback."""
    dev = multicast_route_device(group, proc_net)
    if dev == "lo":
        return
    where = f"through {dev}" if dev else "nowhere (no route)"
    raise LeakRefused(
        f"udp_multicast group {group} routes {where}, not through the loopback interface: "
        "frames could leave this machine. Run inside a private network namespace "
        "(`unshare -n sh -c 'ip link set lo up; ip route add 224.0.0.0/4 dev lo; exec ...'`; "
        "`drive-hil run` makes one itself), or pass --lan to send on the network on purpose."
    )


#: options python-can reads for every interface (BusABC and its configuration)
_GENERIC_OPTIONS = {"bitrate", "data_bitrate", "fd", "timing", "receive_own_messages",
                    "can_filters", "hop_limit"}


def bus_options(interface: str) -> set[str] | None:
    """The keyword options python-can's ``interface`` takes, or None where they cannot be
    read (its module does not import here). An option outside them would be ignored."""
    try:
        import can

        module, cls_name = can.interfaces.BACKENDS[interface]
        cls = getattr(importlib.import_module(module), cls_name)
        params = inspect.signature(cls.__init__).parameters
    except Exception:  # a backend that needs a vendor library: python-can checks it later
        return None
    named = {n for n, p in params.items()
             if p.kind not in (p.VAR_KEYWORD, p.VAR_POSITIONAL) and n not in ("self", "channel")}
    return named | _GENERIC_OPTIONS


def open_bus(spec: str | BusSpec, *, lan: bool = False, **extra: Any) -> can.BusABC:
    """Open the python-can bus a spec names; udp_multicast only when confined (or ``lan``)."""
    bs = spec if isinstance(spec, BusSpec) else parse_spec(spec)
    known = bus_options(bs.interface)
    unknown = sorted(set(bs.options) - known) if known is not None else []
    if unknown:
        raise BusSpecError(f"unknown bus option {', '.join(unknown)} for python-can's "
                           f"{bs.interface} interface; it takes {', '.join(sorted(known or ()))}")
    kwargs: dict[str, Any] = {**bs.options, **extra}
    if bs.is_multicast and not lan:
        check_multicast_confined(bs.channel)
        kwargs.setdefault("hop_limit", 1)
    if bs.interface == "socketcan" and not socketcan_up(bs.channel):
        raise BusSpecError(
            f"socketcan interface {bs.channel} is not available or not up on this kernel "
            "(see `drive-hil vcan up`, or use --bus auto / udp_multicast)"
        )
    import can

    try:
        return can.Bus(interface=bs.interface, channel=bs.channel, **kwargs)
    except (can.CanError, OSError, ImportError, TypeError, ValueError) as exc:
        raise BusSpecError(f"cannot open bus {bs}: {exc}") from exc


#: bus-spec options drive-hil's own frame links take (the others are python-can's)
LINK_OPTIONS = ("link", "fd", "port", "port_per_axis", "hop_limit")


def open_link(spec: str | BusSpec, *, lan: bool = False, axis: int = 0,
              receive_ids: Iterable[int] | None = None, fd: bool = False,
              busy_poll_s: float = 0.0) -> FrameLink:
    """The frame link a spec names, its receive filters set before the first frame.

    ``socketcan`` and ``udp_multicast`` get drive-hil's lean links (raw AF_CAN; multicast
    datagrams in python-can's format, axis n on ``port + n``); any other interface, or the
    option ``link=python-can``, goes through python-can's bus (:class:`BusLink`).
    """
    bs = spec if isinstance(spec, BusSpec) else parse_spec(spec)
    opts = dict(bs.options)
    kind = opts.pop("link", "lean")
    if kind not in ("lean", "python-can"):
        raise BusSpecError(f"bus option link={kind!r}: expected lean or python-can")
    fd = bool(opts.pop("fd", fd))
    per_axis = bool(opts.pop("port_per_axis", True))
    port = opts.pop("port", None)
    if bs.is_multicast:
        if not lan:
            check_multicast_confined(bs.channel)
        base = DEFAULT_MULTICAST_PORT if port is None else port
        if not isinstance(base, int) or not 0 < base + axis < 65536:
            raise BusSpecError(f"bus option port={port!r}: expected a UDP port number")
        port = base + axis if per_axis else base
    elif port is not None:
        opts["port"] = port
    link: FrameLink
    if kind == "lean" and bs.interface in LEAN_INTERFACES:
        unknown = sorted(set(opts) - {"hop_limit"})
        if unknown:
            raise BusSpecError(f"unknown bus option {', '.join(unknown)} for {bs.interface} "
                               f"({did_you_mean(unknown[0], LINK_OPTIONS)}"
                               f"drive-hil's link takes {', '.join(LINK_OPTIONS)}; "
                               "link=python-can passes options to python-can)")
        if bs.interface == "socketcan":
            if not socketcan_up(bs.channel):
                raise BusSpecError(f"socketcan interface {bs.channel} is not available or not "
                                   "up on this kernel (see `drive-hil vcan up`, or use --bus "
                                   "auto / udp_multicast)")
            link = SocketcanLink(bs.channel, fd=fd, busy_poll_s=busy_poll_s)
        else:
            link = McastLink(bs.channel, port, int(opts.get("hop_limit", 1)), fd=fd,
                             busy_poll_s=busy_poll_s)
    else:
        if bs.is_multicast:
            opts["port"] = port
        if fd:
            opts["fd"] = True
        filters = receive_filters(receive_ids) if receive_ids is not None else None
        extra = {"can_filters": filters} if filters is not None else {}
        link = BusLink(open_bus(BusSpec(bs.interface, bs.channel, opts), lan=lan, **extra),
                       fd=fd)
        return link
    if receive_ids is not None:
        link.set_filters(receive_ids)
    return link
