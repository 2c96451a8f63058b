"""Bus specs and the udp_multicast leak guard."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from drive_hil.errors import BusSpecError, LeakRefused
from drive_hil.wire.bus import (
    DEFAULT_MULTICAST_GROUP,
    check_multicast_confined,
    multicast_route_device,
    open_bus,
    parse_spec,
    resolve_auto,
    socketcan_up,
)

HEADER = "Iface\tDestination\tGateway \tFlags\tRefCnt\tUse\tMetric\tMask\t\tMTU\tWindow\tIRTT\n"


def _fake_proc(tmp_path: Path, routes: list[str], devs: list[str]) -> Path:
    (tmp_path / "route").write_text(HEADER + "".join(r + "\n" for r in routes))
    dev_lines = "Inter-|   Receive\n face |bytes\n" + "".join(f"  {d}: 0 0\n" for d in devs)
    (tmp_path / "dev").write_text(dev_lines)
    return tmp_path


DEFAULT_VIA_ETH0 = "eth0\t00000000\t010200C0\t0003\t0\t0\t0\t00000000\t0\t0\t0"
MULTICAST_VIA_LO = "lo\t000000E0\t00000000\t0001\t0\t0\t0\t000000F0\t0\t0\t0"
MULTICAST_VIA_VETH = "veth0\t000000E0\t00000000\t0001\t0\t0\t0\t000000F0\t0\t0\t0"


def test_spec_parsing() -> None:
    s = parse_spec("socketcan:vcan0")
    assert (s.interface, s.channel, s.options) == ("socketcan", "vcan0", {})
    s = parse_spec("pcan:PCAN_USBBUS1,bitrate=500000,fd=true")
    assert s.options == {"bitrate": 500000, "fd": True}
    assert str(parse_spec(f"udp_multicast:{DEFAULT_MULTICAST_GROUP}")).startswith("udp_multicast:")
    for bad in ["vcan0", "socketcan:", ":x", "nope:x", "udp_multicast:10.0.0.1",
                "virtual:x,noequals"]:
        with pytest.raises(BusSpecError):
            parse_spec(bad)


def test_auto_picks_socketcan_only_where_vcan0_is_up() -> None:
    expected = "socketcan" if socketcan_up("vcan0") else "udp_multicast"
    assert resolve_auto().interface == expected
    assert parse_spec("auto").interface == expected


@pytest.mark.parametrize(
    ("routes", "devs", "confined"),
    [
        ([DEFAULT_VIA_ETH0], ["lo", "eth0"], False),
        ([DEFAULT_VIA_ETH0, MULTICAST_VIA_LO], ["lo", "eth0"], True),  # longest prefix wins
        ([MULTICAST_VIA_VETH], ["lo", "veth0"], False),
        ([], ["lo"], False),  # no route at all
    ],
)
def test_guard_follows_the_route_to_the_group(tmp_path: Path, routes: list[str],
                                              devs: list[str], confined: bool) -> None:
    proc = _fake_proc(tmp_path, routes, devs)
    if confined:
        check_multicast_confined(DEFAULT_MULTICAST_GROUP, proc)
        assert multicast_route_device(DEFAULT_MULTICAST_GROUP, proc) == "lo"
    else:
        with pytest.raises(LeakRefused, match="--lan"):
            check_multicast_confined(DEFAULT_MULTICAST_GROUP, proc)


def test_ipv6_group_needs_a_loopback_only_namespace(tmp_path: Path) -> None:
    check_multicast_confined("ff15::1", _fake_proc(tmp_path, [], ["lo"]))
    with pytest.raises(LeakRefused):
        check_multicast_confined("ff15::1", _fake_proc(tmp_path, [], ["lo", "eth0"]))


def test_open_bus_refuses_on_this_hosts_namespace() -> None:
    """On the host, the route to 239/8 goes through a real interface: refuse, do not send."""
    if multicast_route_device(DEFAULT_MULTICAST_GROUP) == "lo":
        pytest.skip("this test process already runs in a loopback-only namespace")
    with pytest.raises(LeakRefused):
        open_bus(f"udp_multicast:{DEFAULT_MULTICAST_GROUP}")


def test_a_side_started_alone_refuses_outside_a_namespace(scenario_path: Path) -> None:
    if multicast_route_device(DEFAULT_MULTICAST_GROUP) == "lo":
        pytest.skip("this test process already runs in a loopback-only namespace")
    for role in ("emulator", "controller"):
        r = subprocess.run(
            [sys.executable, "-m", "drive_hil.cli", role, str(scenario_path), "--bus",
             f"udp_multicast:{DEFAULT_MULTICAST_GROUP}"],
            capture_output=True, text=True, timeout=60)
        assert r.returncode == 2
        assert "not through the loopback interface" in r.stderr and "--lan" in r.stderr


def test_socketcan_missing_interface_is_a_clear_error() -> None:
    with pytest.raises(BusSpecError, match="not available or not up"):
        open_bus("socketcan:nosuchcan9")
