"""The socketcan path on real vcan0, inside a VM (drive-hil vm), where the host has no CAN.

On a Linux box with vcan0 up, tests/transport runs natively with --bus socketcan:vcan0; here
one VM boot runs the transport contract, the interop tests, the two-process seed scenario
over ``--bus auto`` (which must pick socketcan:vcan0 there) and the CAN FD contract. It boots
at collection and runs beside the host's tests (tests/vm_suite.py). Skipped, with the reason,
where the VM's pieces are missing; .ci/run installs them.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from . import vm_suite

ROOT = Path(__file__).resolve().parent.parent

pytestmark = pytest.mark.vcan


@pytest.mark.skipif(vm_suite.not_needed() is not None, reason=str(vm_suite.not_needed()))
@pytest.mark.timeout(vm_suite.TIMEOUT_S + 100)
def test_socketcan_suite_in_vm(request: pytest.FixtureRequest, tmp_path: Path) -> None:
    # started at collection (tests/conftest.py) so that it runs beside the host's tests;
    # started here when this test runs alone
    job = request.config.stash.get(vm_suite.JOB, None) or vm_suite.start(tmp_path)
    code, stdout, stderr = job.wait(timeout=vm_suite.TIMEOUT_S + 60)
    assert code == 0, stdout[-4000:] + stderr[-3000:]
    assert " passed" in stdout and "failed" not in stdout and "skipped" not in stdout
    # the command was longer than a kernel command line, and reached the guest whole
    assert stdout.strip().splitlines()[-1].strip() == str(len(vm_suite.LONG_WORD))
    rep = json.loads((job.out / "report.json").read_text())
    assert rep["bus"] == "socketcan:vcan0"  # --bus auto took vcan0
    assert rep["provenance"]["dbc"] == "drive_fd.dbc"
    assert rep["passed"] is True and rep["frames"]["lost"] == 0
    assert rep["tracking"]["speed_final_error_rpm"] < 1.0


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
