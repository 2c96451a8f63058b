"""The socketcan path on real vcan0, inside a VM (drive-hil vm), where the host has no CAN.

On a Linux box with vcan0 up, tests/transport runs natively with --bus socketcan:vcan0; here
one VM boot runs the transport contract and the two-process seed scenario over ``--bus auto``
(which must pick socketcan:vcan0 there). Skipped, with the reason, where the VM's pieces are
missing; .ci/run installs them.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from drive_hil.host.vm import VmUnavailable, find_kernel, find_tools
from drive_hil.wire.bus import socketcan_up

ROOT = Path(__file__).resolve().parent.parent

pytestmark = pytest.mark.vcan


def _vm_missing() -> str | None:
    try:
        find_tools()
        find_kernel()
    except VmUnavailable as exc:
        return str(exc)
    return None


@pytest.mark.skipif(socketcan_up("vcan0"), reason="vcan0 is up here: run tests/transport "
                    "with --bus socketcan:vcan0 natively")
@pytest.mark.skipif(_vm_missing() is not None, reason=f"no VM: {_vm_missing()}")
@pytest.mark.timeout(1500)
def test_socketcan_suite_in_vm(tmp_path: Path) -> None:
    out = tmp_path / "vmrun"
    out_fd = tmp_path / "vmrun_fd"
    script = (
        f"{sys.executable} -m pytest -q -p no:cacheprovider tests/transport "
        f"tests/test_vcan_interop.py --bus socketcan:vcan0 --basetemp {tmp_path / 'pt'} && "
        f"{sys.executable} -m drive_hil.cli run scenarios/pmsm_seed.toml --bus auto --no-plots "
        f"--out {out} && "
        # the CAN FD wire contract on real vcan (MTU 72)
        f"{sys.executable} -m drive_hil.cli run scenarios/pmsm_seed_fd.toml "
        f"--bus socketcan:vcan0 --no-plots --set run.duration_s=0.3 --out {out_fd}"
    )
    env = {**os.environ}
    r = subprocess.run([sys.executable, "-m", "drive_hil.cli", "vm", "--rwdir", str(tmp_path),
                        "--timeout", "1400", "--", "sh", "-c", script],
                       capture_output=True, text=True, timeout=1500, cwd=ROOT, env=env)
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-3000:]
    assert " passed" in r.stdout and "failed" not in r.stdout and "skipped" not in r.stdout
    rep = json.loads((out / "report.json").read_text())
    assert rep["bus"] == "socketcan:vcan0"
    assert rep["passed"] is True and rep["frames"]["lost"] == 0
    assert rep["tracking"]["speed_final_error_rpm"] < 1.0
    fd = json.loads((out_fd / "report.json").read_text())
    assert fd["bus"] == "socketcan:vcan0" and fd["provenance"]["dbc"] == "drive_fd.dbc"
    assert fd["passed"] is True and fd["frames"]["lost"] == 0


def test_a_vm_that_does_not_boot_is_stopped_with_everything_below_it(tmp_path: Path) -> None:
    """The boot watchdog of drive-hil vm: a guest that never marks its boot is stopped (its
    whole process group: vng starts qemu below it), and a finished one gives its status."""
    import time

    from drive_hil.host.vm import BOOT_HUNG, _run_vm

    booted = tmp_path / "booted"
    child = tmp_path / "child.pid"
    t0 = time.monotonic()
    hung = _run_vm(["sh", "-c", f"sleep 60 & echo $! > {child}; wait"], dict(os.environ),
                   str(booted), time.monotonic() + 60, boot_timeout_s=1.0)
    assert hung == BOOT_HUNG and time.monotonic() - t0 < 10
    pid = int(child.read_text())
    time.sleep(0.2)
    assert not Path(f"/proc/{pid}").exists() or "Z" in Path(f"/proc/{pid}/stat").read_text(
    ).split()[2]  # the grandchild went with the group
    done = _run_vm(["sh", "-c", f"touch {booted}; exit 3"], dict(os.environ), str(booted),
                   time.monotonic() + 60, boot_timeout_s=5.0)
    assert done == 3


@pytest.mark.skipif(_vm_missing() is not None, reason=f"no VM: {_vm_missing()}")
@pytest.mark.timeout(600)
def test_a_long_command_reaches_the_guest_whole() -> None:
    """virtme passes its command on the kernel command line, which x86 cuts at 2048 bytes: a
    long one used to hang the guest. drive-hil vm hands it over in a file."""
    word = "x" * 3000
    r = subprocess.run([sys.executable, "-m", "drive_hil.cli", "vm", "--timeout", "500", "--",
                        "sh", "-c", f"printf %s {word} | wc -c"],
                       capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    assert r.stdout.strip().splitlines()[-1].strip() == "3000"
