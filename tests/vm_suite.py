"""The socketcan suite in one VM boot, started in the background at collection.

The VM emulates its CPU (TCG) and spends most of its time in Python start-up; the rest of the
suite runs on the host meanwhile, and tests/test_vm_socketcan.py waits for the VM's verdict
at the end. The host's tests are load-proof (they judge against the rig's own overruns), and
the VM's are functional, so the two may share the machine.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import pytest

from drive_hil.host.vm import VmUnavailable, find_kernel, find_tools
from drive_hil.wire.bus import socketcan_up

ROOT = Path(__file__).resolve().parent.parent
TIMEOUT_S = 1400
#: the seed scenario, short: the speed settles by 0.2 s, the estimators need longer
SHORT = "--set run.duration_s=0.2 --set criteria.estimate_rel_error=inf"
#: makes the guest's command longer than a kernel command line can carry
LONG_WORD = "x" * 3000


def vm_missing() -> str | None:
    try:
        find_tools()
        find_kernel()
    except VmUnavailable as exc:
        return str(exc)
    return None


def not_needed() -> str | None:
    """Why the VM suite does not run here, or None."""
    if socketcan_up("vcan0"):
        return "vcan0 is up here: run tests/transport with --bus socketcan:vcan0 natively"
    missing = vm_missing()
    return f"no VM: {missing}" if missing else None


@dataclass
class VmJob:
    proc: subprocess.Popen[bytes]
    dir: Path

    @property
    def out(self) -> Path:
        return self.dir / "vmrun"

    def wait(self, timeout: float) -> tuple[int, str, str]:
        try:
            code = self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.stop()
            raise
        return (code, (self.dir / "stdout").read_text(errors="replace"),
                (self.dir / "stderr").read_text(errors="replace"))

    def stop(self) -> None:
        if self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()


def start(base: Path | None = None) -> VmJob:
    """Boot the VM and run, inside it: the transport contract and the interop tests on
    vcan0, and one `drive-hil run` of the CAN FD seed scenario over ``--bus auto`` (the
    classic contract crosses vcan0 in both: the nodes of the contract tests, the emulator
    process and the C controller of the interop test)."""
    d = Path(tempfile.mkdtemp(prefix="drive-hil-vm-suite-", dir=base))
    out = d / "vmrun"
    # the C controller of the interop test, built here: cantools and cc under CPU emulation
    # take two and a half minutes; where this fails, the guest builds it itself
    prebuilt = ""
    with contextlib.suppress(OSError, subprocess.SubprocessError):
        from .test_vcan_interop import build_c_controller

        prebuilt = f"DRIVE_HIL_C_CONTROLLER={build_c_controller(d / 'c_controller')} "
    script = (
        f"DRIVE_HIL_NO_MF4=1 {prebuilt}{sys.executable} -m pytest -q -p no:cacheprovider "
        "tests/transport "
        f"tests/test_vcan_interop.py --bus socketcan:vcan0 --basetemp {d / 'pt'} && "
        # two processes on real vcan, `auto` resolving to it, the CAN FD wire contract (MTU
        # 72); 0.2 s, the estimates unjudged: the emulated CPU is slow, and the estimators'
        # convergence is the host's to test
        f"{sys.executable} -m drive_hil.cli run scenarios/pmsm_seed_fd.toml --bus auto "
        f"--no-plots {SHORT} --out {out} && "
        # virtme passes its command on the kernel command line, which x86 cuts at 2048 bytes
        # (a long one used to hang the guest): drive-hil vm hands it over in a file
        f"printf %s {LONG_WORD} | wc -c"
    )
    with open(d / "stdout", "wb") as so, open(d / "stderr", "wb") as se:
        proc = subprocess.Popen(
            [sys.executable, "-m", "drive_hil.cli", "vm", "--rwdir", str(d), "--timeout",
             str(TIMEOUT_S), "--", "sh", "-c", script],
            stdout=so, stderr=se, cwd=ROOT, start_new_session=True)
    return VmJob(proc, d)


JOB = pytest.StashKey[VmJob]()
