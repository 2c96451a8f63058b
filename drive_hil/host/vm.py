"""``drive-hil vm -- CMD``: run CMD inside a small VM that has real SocketCAN (vcan0).

For machines whose own kernel has no CAN: virtme-ng boots a distribution kernel (Debian:
``linux-image-amd64``, which ships the vcan and can-raw modules) with ``qemu-system-x86``
over the host's own filesystem, read-only except the project directory and the directories
named with ``--rwdir``. The caller's working directory and environment (PATH, an active
virtual environment, PYTHONPATH) are carried in, vcan0 is created and up before CMD runs,
CMD's output streams through and its exit status is passed back.

KVM is used only with ``--kvm`` (on some hosts /dev/kvm exists but hangs); without it QEMU
emulates the CPU (TCG): about ten times slower Python, fine for functional tests, not for
timing figures.
"""

from __future__ import annotations

import contextlib
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from drive_hil.errors import HilError

CARRIED_ENV = ("PATH", "VIRTUAL_ENV", "PYTHONPATH", "PYTHONHASHSEED", "HOME", "LANG", "CI",
               "DRIVE_HIL_DBC", "TZ")


class VmUnavailable(HilError):
    """Something the VM needs is missing; the message names the install line."""


def _version_key(path: Path) -> tuple[int, ...]:
    return tuple(int(n) for n in re.findall(r"\d+", path.name))


def find_kernel(boot: Path = Path("/boot"), modules: Path = Path("/lib/modules")) -> Path:
    """The newest /boot/vmlinuz-* whose module tree has vcan."""
    kernels = sorted(boot.glob("vmlinuz-*"), key=_version_key, reverse=True)
    for k in kernels:
        ver = k.name.removeprefix("vmlinuz-")
        if list((modules / ver).glob("kernel/drivers/net/can/vcan.ko*")):
            return k
    raise VmUnavailable(
        "no kernel with the vcan module in /boot "
        "(Debian: apt-get install linux-image-amd64)"
    )


def find_tools() -> tuple[str, str]:
    vng = shutil.which("vng") or _beside_python("vng")
    if not vng:
        raise VmUnavailable("virtme-ng is not installed (pip install virtme-ng, or "
                            "pip install -e '.[vm]')")
    qemu = shutil.which("qemu-system-x86_64")
    if not qemu:
        raise VmUnavailable("qemu is not installed (Debian: apt-get install qemu-system-x86)")
    return vng, qemu


def _beside_python(name: str) -> str | None:
    p = Path(sys.executable).parent / name
    return str(p) if p.exists() else None


def guest_script(cmd: list[str], cwd: str, env: dict[str, str], txqueuelen: int = 1000,
                 booted: str | None = None) -> str:
    exports = "".join(f"export {k}={shlex.quote(v)}; " for k, v in env.items())
    # the first thing the guest does: say it booted (the host's boot watchdog waits for it)
    mark = f"touch {shlex.quote(booted)}; " if booted else ""
    return (
        f"{mark}set -e; modprobe vcan; modprobe can-raw; "
        f"ip link add vcan0 type vcan; ip link set vcan0 txqueuelen {txqueuelen}; "
        "ip link set vcan0 mtu 72; "  # CAN FD frames (CANFD_MTU)
        "ip link set up vcan0; ip link set lo up; "
        f"{exports}cd {shlex.quote(cwd)}; set +e; {shlex.join(cmd)}"
    )


def vm_argv(cmd: list[str], *, cwd: str, rwdirs: list[str], kvm: bool = False,
            memory: str = "2G", cpus: int = 2, booted: str | None = None,
            script_dir: str | None = None) -> list[str]:
    """The vng command line. ``script_dir`` (a folder the guest shares): the guest's script
    goes into a file there and the kernel command line carries only ``sh FILE`` (virtme
    passes --exec on the kernel command line, which x86 cuts at 2048 bytes: a long script
    is cut and the guest's init waits forever)."""
    vng, _ = find_tools()
    kernel = find_kernel()
    env = {k: os.environ[k] for k in CARRIED_ENV if k in os.environ}
    venv_bin = str(Path(sys.executable).parent)
    env["PATH"] = venv_bin + os.pathsep + env.get("PATH", "/usr/bin:/bin")
    argv = [vng, "--force-9p", "--run", str(kernel), "--memory", memory, "--cpus", str(cpus),
            "--cwd", cwd]
    if not kvm:
        argv.insert(1, "--disable-kvm")
    for d in dict.fromkeys(rwdirs):
        argv += ["--rwdir", d]
    script = guest_script(cmd, cwd, env, booted=booted)
    if script_dir is not None:
        path = os.path.join(script_dir, "guest.sh")
        Path(path).write_text(script + "\n")
        script = f"sh {shlex.quote(path)}"
    argv += ["--exec", script]
    return argv


def run_in_vm(cmd: list[str], *, rwdirs: list[str], kvm: bool = False,
              timeout_s: float = 1800.0, boot_timeout_s: float = 240.0) -> int:
    """Run ``cmd`` in the VM and return its exit status (124: no end within ``timeout_s``).
    A VM whose guest has not started its script ``boot_timeout_s`` after launch is stopped
    and started once more."""
    if not cmd:
        raise HilError("drive-hil vm needs a command after --")
    cwd = os.getcwd()
    # vng finds virtme-run on PATH
    env = {**os.environ, "PATH": str(Path(sys.executable).parent) + os.pathsep
           + os.environ.get("PATH", "")}
    deadline = time.monotonic() + timeout_s
    for attempt in (1, 2):
        with tempfile.TemporaryDirectory(prefix="drive-hil-vm-") as shared:
            booted = os.path.join(shared, "booted")
            argv = vm_argv(cmd, cwd=cwd, rwdirs=[cwd, *rwdirs, shared], kvm=kvm,
                           booted=booted, script_dir=shared)
            code = _run_vm(argv, env, booted, deadline, boot_timeout_s)
        if code != BOOT_HUNG:
            return code
        print(f"drive-hil vm: the VM did not boot within {boot_timeout_s:.0f} s "
              f"(attempt {attempt} of 2)" + ("; starting it again" if attempt == 1 else ""),
              file=sys.stderr)
    return 124


#: the guest never reached its script: a QEMU boot that hung (seen now and then under TCG)
BOOT_HUNG = -1000


def _run_vm(argv: list[str], env: dict[str, str], booted: str, deadline: float,
            boot_timeout_s: float) -> int:
    """Run the VM in a process group of its own (vng starts qemu below it: a timeout must
    stop them all); BOOT_HUNG when the guest does not mark its boot in time."""
    proc = subprocess.Popen(argv, env=env, stdin=subprocess.DEVNULL, start_new_session=True)
    boot_by = time.monotonic() + boot_timeout_s
    try:
        while True:
            try:
                return proc.wait(timeout=0.5)
            except subprocess.TimeoutExpired:
                pass
            now = time.monotonic()
            if not os.path.exists(booted) and now > boot_by:
                _kill_group(proc)
                return BOOT_HUNG
            if now > deadline:
                _kill_group(proc)
                print("drive-hil vm: the VM did not finish within its timeout", file=sys.stderr)
                return 124
    except BaseException:
        _kill_group(proc)
        raise


def _kill_group(proc: subprocess.Popen[bytes]) -> None:
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
