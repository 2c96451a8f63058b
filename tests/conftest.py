"""Test-wide guards: no multicast leaves the machine, no bus or child process outlives a test.

``--bus SPEC`` selects the transport the contract tests in tests/transport run on (default
``virtual``); the same files run on udp_multicast inside a namespace and on socketcan in the
VM (see tests/test_two_process.py and .ci/run).
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import weakref
from pathlib import Path
from typing import Any

if os.environ.get("DRIVE_HIL_NO_MF4"):
    # python-can imports its MF4 writer (asammdf, pandas) with the others: about 30 s of an
    # emulated VM's start-up, for tests that write no MF4 (tests/vm_suite.py sets this)
    sys.modules.setdefault("asammdf", None)  # type: ignore[arg-type]

import can
import pytest
from can.interfaces.udp_multicast import bus as udp_bus
from hypothesis import settings

from drive_hil.wire.bus import check_multicast_confined

ROOT = Path(__file__).resolve().parent.parent

# no verdict may depend on host load: hypothesis's per-example wall-time deadline is one
settings.register_profile("drive_hil", deadline=None)
settings.load_profile("drive_hil")


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--bus", default="virtual:pytest",
                     help="bus spec for the transport contract tests (tests/transport)")


#: modules whose tests start node processes, clusters or wheel builds (seconds each)
_PROCESS_MODULES = {"test_cluster", "test_cli_library", "test_external", "test_fd"}


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """``-m quick`` (under two minutes): every test that starts no node processes, no
    namespace, no cluster, no wheel build and no VM. The VM's socketcan suite starts now,
    in the background, and its test goes last (tests/vm_suite.py)."""
    slow = {"netns", "slow", "vcan"}
    for item in items:
        module = item.nodeid.split("::")[0].rsplit("/", 1)[-1].removesuffix(".py")
        if not slow & {m.name for m in item.iter_markers()} and module not in _PROCESS_MODULES:
            item.add_marker(pytest.mark.quick)


@pytest.hookimpl(trylast=True)
def pytest_configure(config: pytest.Config) -> None:
    # a suite started in the background of a non-interactive shell (`cmd &`) inherits SIGINT
    # ignored, and so does every child it starts: python-can's logger, which these tests stop
    # with SIGINT as a user's Ctrl-C would, would then never stop
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)


def pytest_collection_finish(session: pytest.Session) -> None:
    from . import vm_suite

    # the Python-engine pass goes after the other host tests, beside the VM's wait
    late = [i for i in session.items if i.name == "test_the_cross_process_files_pass_on_the_"
            "python_engine"]
    for item in late:
        session.items.remove(item)
        session.items.append(item)
    vm = [i for i in session.items if i.name == "test_socketcan_suite_in_vm"]
    worker = hasattr(session.config, "workerinput")  # under xdist the test starts its own
    if not vm or worker or vm_suite.not_needed() is not None or session.config.option.collectonly:
        return
    session.items.remove(vm[0])
    session.items.append(vm[0])
    session.config.stash[vm_suite.JOB] = vm_suite.start()


def pytest_unconfigure(config: pytest.Config) -> None:
    from . import vm_suite

    job = config.stash.get(vm_suite.JOB, None)
    if job is not None:  # a session cut short leaves no VM behind
        job.stop()


@pytest.fixture(scope="session")
def bus_spec(request: pytest.FixtureRequest) -> str:
    return str(request.config.getoption("--bus"))


# ---- 1. a multicast datagram that could leave this machine fails the test instead of sending
_original_send = udp_bus.GeneralPurposeUdpMulticastBus.send


def _guarded_send(self, data, timeout=None):  # type: ignore[no-untyped-def]
    check_multicast_confined(self.group)  # raises LeakRefused: nothing is sent
    return _original_send(self, data, timeout)


udp_bus.GeneralPurposeUdpMulticastBus.send = _guarded_send  # type: ignore[method-assign]


# ---- 2. buses opened by a test must be shut down by it
_open_buses: weakref.WeakSet[can.BusABC] = weakref.WeakSet()
_original_init = can.BusABC.__init__


def _tracking_init(self, *args, **kwargs):  # type: ignore[no-untyped-def]
    _original_init(self, *args, **kwargs)
    _open_buses.add(self)


can.BusABC.__init__ = _tracking_init  # type: ignore[method-assign]


@pytest.fixture(autouse=True)
def _no_leaked_buses():
    before = set(_open_buses)
    yield
    leaked = [b for b in _open_buses if b not in before and not getattr(b, "_is_shutdown", True)]
    for b in leaked:
        b.shutdown()
    assert not leaked, f"test left buses open: {leaked}"


# ---- 3. child processes started by a test must have ended by its end
def _children() -> set[int]:
    pids: set[int] = set()
    task_dir = Path(f"/proc/{os.getpid()}/task")
    for task in task_dir.iterdir() if task_dir.exists() else []:
        with contextlib.suppress(OSError):
            pids.update(int(p) for p in (task / "children").read_text().split())
    return {p for p in pids if not _is_resource_tracker(p)}


def _is_resource_tracker(pid: int) -> bool:
    """multiprocessing's resource tracker (started by Dask's LocalCluster) lives as long as
    the interpreter that started it, by design: not a leak."""
    try:
        return b"multiprocessing.resource_tracker" in Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return False


@pytest.fixture(autouse=True)
def _no_leaked_processes():
    before = _children()
    yield
    leaked = _children() - before
    for pid in leaked:
        with contextlib.suppress(OSError):
            os.kill(pid, 9)
    assert not leaked, f"test left child processes running: {sorted(leaked)}"


# ---- 4. every report.json a test leaves validates against `drive-hil schema report`
_validator: Any = None


def _report_validator() -> Any:
    global _validator
    if _validator is None:
        import jsonschema

        from drive_hil.schema import report_schema

        _validator = jsonschema.Draft202012Validator(report_schema())
    return _validator


def invalid_report(path: Path) -> str | None:
    """Why the report at ``path`` fails its schema, or None."""
    import json

    try:
        doc = json.loads(path.read_text())
    except ValueError as exc:
        return f"not JSON: {exc}"
    errors = sorted(_report_validator().iter_errors(doc), key=lambda e: list(e.path))
    return "; ".join(f"{'/'.join(map(str, e.path)) or '(top)'}: {e.message[:200]}"
                     for e in errors[:5]) or None


@pytest.fixture(autouse=True)
def _reports_match_their_schema(request: pytest.FixtureRequest):
    yield
    tmp = request.node.funcargs.get("tmp_path")
    if tmp is None:
        return
    bad = {str(p): why for p in Path(tmp).rglob("report.json")
           if p.is_file() and (why := invalid_report(p))}
    assert not bad, f"reports that fail drive-hil schema report: {bad}"


@pytest.fixture
def scenario_path() -> Path:
    return ROOT / "scenarios" / "pmsm_seed.toml"
