"""Node processes and ``drive-hil run``: two OS processes on one bus, outputs merged.

Each node subcommand (``drive-hil emulator``, ``drive-hil controller``) writes its own results
to the output directory; ``run`` starts both, waits for them with a bound, and merges their
files into ``report.json`` with plots. A node that crashes leaves the other to reach its
bounded end (the emulator's watchdog, the controller's peer timeout), and ``run`` reports it.

Whatever ends a run leaves its records: the emulator streams frames and trace to spool files
(:mod:`drive_hil.records`) that ``run`` turns into the log and ``trace.npz`` even when the
emulator was killed. SIGINT or SIGTERM to ``run`` (or its process group) stops both nodes
within a second; the report says ``interrupted`` and ``run`` exits 130 or 143. The wall
timeout sends SIGTERM, then SIGKILL after a grace period.
"""

from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import json
import os
import resource
import signal
import stat
import subprocess
import sys
import threading
import time
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any, cast

import numpy as np

from drive_hil import motors
from drive_hil.config import Scenario
from drive_hil.engine_choice import requested as requested_engine
from drive_hil.errors import BusSpecError, ConfigError, Interrupted, LeakRefused
from drive_hil.faults import with_fault_roles
from drive_hil.host import netns
from drive_hil.host import realtime as host_realtime
from drive_hil.jsonout import clean, json_default
from drive_hil.records import (
    FRAMES_SPOOL,
    TRACE_NPZ,
    TRACE_SPOOL,
    RecordError,
    Reserve,
    StreamRecorder,
    finalize,
    has_spools,
    remove_outputs,
)
from drive_hil.signals import NODE, STOP_SIGNALS
from drive_hil.summaries import ControllerSummary, EmulatorSummary
from drive_hil.trace import MemoryTrace, NpzTrace, SpoolTrace, TraceSource
from drive_hil.wire.bus import BusSpec, check_multicast_confined, open_link
from drive_hil.wire.frames import heard
from drive_hil.wire.protocol import Protocol

EMULATOR_JSON = "emulator.json"
CONTROLLER_JSON = "controller.json"
REPORT_JSON = "report.json"
ESTIMATES_NPZ = "estimates.npz"
#: a node gets this long after SIGTERM to write its records before SIGKILL
GRACE_S = 5.0
#: every file a run writes (the log file's name comes from the scenario)
OUTPUTS = (EMULATOR_JSON, CONTROLLER_JSON, REPORT_JSON, TRACE_NPZ, FRAMES_SPOOL, TRACE_SPOOL,
           ESTIMATES_NPZ,
           "speed.png", "currents.png", "voltages.png", "estimates.png")


#: room each process holds on the output's disk for its results (a report.json of a long
#: run with faults is about 20 kB; emulator.json about 3 kB, controller.json 2 kB)
RESERVE_BYTES = {"run": 256 << 10, "emulator": 64 << 10, "controller": 16 << 10}
#: how a node's or run's own line about an unwritable record begins
DISK_LINE = "drive-hil: error: cannot write "
STOPPED_LINES = (b"drive-hil emulator: stopped: ", b"drive-hil controller: stopped: ")


def disk_line(error: str, report_written: bool, out: Path) -> str:
    """The one line of a run whose records did not all fit: what failed, what was kept."""
    kept = (f"report in {out / REPORT_JSON}" if report_written
            else "no report.json: not one byte fits")
    return f"{error} ({kept})"


def _finalize_keeping(out: Path, sc: Scenario,
                      problems: list[str]) -> tuple[int | None, str | None]:
    """The log and trace.npz (with the speed reference, ``omega_ref``) from the spools: the
    frames logged, and a record that cannot be written (a full disk) as its line, the
    partial file removed and its spool kept."""
    from drive_hil.references import reference_column

    if not has_spools(out):
        return None, None
    try:
        return finalize(out, sc.run.log_file,
                        derived={"omega_ref": reference_column(sc.reference)}), None
    except RecordError as exc:
        problems.append(f"rig: {exc}")
        return None, str(exc)


def _write_report(out: Path, report: dict[str, Any]) -> bool:
    """report.json, its verdict first; False when not even it fits (a full disk), which the
    caller says."""
    from drive_hil.report import verdict_first

    try:
        write_json(out / REPORT_JSON, clean(verdict_first(report)))
    except RecordError:
        return False
    return True


def write_json(path: Path, data: dict[str, Any]) -> None:
    tmp = path.with_suffix(".tmp")
    try:
        tmp.write_text(json.dumps(data, indent=2, default=json_default, allow_nan=False) + "\n")
        tmp.replace(path)
    except OSError as exc:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise RecordError(f"cannot write {path}: {exc.strerror or exc}") from exc


def ensure_out(out: Path, sc: Scenario) -> None:
    """``out`` exists as a writable folder, and so does the folder of the run's log file
    (checked now: a run must not fail at its end and lose its record)."""
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out}: exists and is not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"--out {out}: cannot create it: {exc.strerror or exc}") from exc
    if not os.access(out, os.W_OK | os.X_OK):
        raise ConfigError(f"--out {out}: not writable")
    log_dir = (out / sc.run.log_file).parent
    try:
        log_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"run.log_file {sc.run.log_file}: cannot create {log_dir}: "
                          f"{exc.strerror or exc}") from exc
    if not os.access(log_dir, os.W_OK | os.X_OK):
        raise ConfigError(f"run.log_file {sc.run.log_file}: {log_dir} is not writable")


def prepare_out(out: Path, sc: Scenario) -> None:
    """``out`` exists as a writable folder, without the files of an earlier run."""
    ensure_out(out, sc)
    remove_outputs(out, (*OUTPUTS, sc.run.log_file))


@contextlib.contextmanager
def interruptible() -> Iterator[None]:
    """SIGINT and SIGTERM raise :class:`Interrupted` in this process while inside."""
    def handler(signum: int, frame: Any) -> None:
        raise Interrupted(signum)

    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


PR_SET_PDEATHSIG = 1
#: what a node process never needs: the other node, log writers' and plotting's heavy parts
_FOREIGN = ("asammdf", "pandas", "dask", "distributed", "matplotlib")


def foreign_modules(role: str) -> list[str]:
    """The modules of this node process that it should not hold (tested): the other node's
    code and what only the orchestration uses."""
    other = "drive_hil.controller" if role == "emulator" else "drive_hil.emulator"
    return sorted(m for m, mod in sys.modules.items() if mod is not None and (
        m == other or m.startswith(other + ".") or m.split(".")[0] in _FOREIGN))


#: drive-hil run's start gate of a node it started, "READY_FD,GO_FD" (docs/protocol.md)
START_GATE_ENV = "DRIVE_HIL_START_GATE"


def pass_start_gate() -> None:
    """Under `drive-hil run`: tell run that this node is ready (imports done, bus open, plant
    built) and wait until run lets both go. So run.startup_timeout_s counts from when both
    nodes can talk: a loaded host that takes longer to start one node than the timeout never
    makes a missing peer. Run closes the gate when both are ready, when either node has
    ended, on a signal and at its wall timeout; its death closes it too. Alone: nothing."""
    gate = os.environ.pop(START_GATE_ENV, "")
    try:
        ready, go = (int(fd) for fd in gate.split(","))
        if not all(stat.S_ISFIFO(os.fstat(fd).st_mode) for fd in (ready, go)):
            return  # not run's pipes: an inherited variable
    except (ValueError, OSError):
        return
    try:
        os.write(ready, b"r")
        os.close(ready)
        os.read(go, 1)  # EOF: run closed the gate (a signal meanwhile stays pending)
    except OSError:
        pass
    finally:
        with contextlib.suppress(OSError):
            os.close(go)


def _node_loop() -> Any:
    """The node's run loop: interruptible by the first signal, by none after it. In a
    process started without the CLI's node command (tests), the handlers come here."""
    if signal.getsignal(signal.SIGINT) != NODE._handle:
        NODE.install()
    return NODE.loop()


#: listen before talk at least this long: a handshaking emulator offers every 20 ms
LISTEN_MIN_S = 0.05


def check_axis_free(sc: Scenario, spec: BusSpec, link: Any) -> None:
    """Listen for another emulator on the axis, by any frame only an emulator sends there:
    its EmulatorStatus (every status period from power-up, of simulated time in lockstep,
    which can be far apart in wall time), its sensor frames (every period) and its start-up
    offers (every 20 ms). Heard within 1.5 status periods (at least 50 ms), the run is
    refused."""
    try:
        proto = Protocol(sc.run.axis, frame_format=sc.run.frame_format)
        # what a controller of the axis hears: all sent by that axis's emulator only
        busy = heard(link, proto.controller_rx_ids(),
                     max(1.5 * sc.run.status_period_s, LISTEN_MIN_S))
    finally:
        link.close()
    if busy:
        raise ConfigError(f"axis {sc.run.axis} of {spec} is in use: another emulator's "
                          "EmulatorStatus was heard there (another run on this bus and axis? "
                          "use --set run.axis=N or another bus)")


def _die_with_parent() -> None:
    """In a child before exec: SIGKILL when the parent dies, whatever kills it."""
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)


def _node_child() -> None:
    """In a node child before exec: dies with its parent, and SIGINT and SIGTERM blocked (a
    blocked signal stays pending across exec) until the node's CLI has its handler: a signal
    at any moment from the process's birth is taken (drive_hil.signals)."""
    _die_with_parent()
    signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)


def exit_status_for(signum: int | None, passed: bool) -> int:
    if signum is not None:
        return 128 + signum
    return 0 if passed else 1


def exit_status(report: dict[str, Any], signum: int | None = None) -> int:
    from drive_hil.report import exit_status as of_report

    return of_report(report, signum)


def failed_side(problems: list[str]) -> str:
    from drive_hil.report import failed_side as of_problems

    return of_problems(problems)


# ----------------------------------------------------------------------------- node processes


def _link(sc: Scenario, spec: BusSpec, lan: bool, role: str) -> Any:
    """The node's frame link, with its receive filters from the first frame
    (``run.receive_filters``)."""
    ids = None
    if sc.run.receive_filters:
        p = Protocol(sc.run.axis, frame_format=sc.run.frame_format)
        ids = p.emulator_rx_ids() if role == "emulator" else p.controller_rx_ids()
    return open_link(spec, lan=lan, axis=sc.run.axis, receive_ids=ids,
                     fd=sc.run.frame_format == "fd", busy_poll_s=sc.run.busy_poll_s())


def run_emulator_process(sc: Scenario, spec: BusSpec, out: Path, lan: bool,
                         progress: bool, standalone: bool = False) -> int:
    requested_engine()  # a wrong DRIVE_HIL_ENGINE is one line before anything runs
    if standalone:  # alone on a bus: listen before talking (drive-hil run did it for its own)
        check_axis_free(sc, spec, _link(sc, spec, lan, "emulator"))
        prepare_out(out, sc)
    else:
        ensure_out(out, sc)
    # command-side faults set to "auto": the emulator applies them when it runs alone
    sc = dataclasses.replace(sc, faults=with_fault_roles(sc.faults, emulator_alone=standalone))
    applied = host_realtime.apply(sc, "emulator")
    link = _link(sc, spec, lan, "emulator")
    plant = motors.get(sc.motor.kind).make_plant(sc)
    with Reserve(out, "emulator", RESERVE_BYTES["emulator"]) as reserve:
        recorder = StreamRecorder(out, plant.trace_names)
        try:
            node = motors.emulator_node(sc, link, plant=plant, progress=progress,
                                        recorder=recorder)
            node.pending_signal = NODE.pending
            pass_start_gate()
            with _node_loop():
                result = node.run()
        finally:
            link.close()
            recorder.close()
        reserve.release()  # the results take the room held for them
        summary = result.summary()
        series = summary.pop("estimates_series", {})
        if series:  # columns in a file of their own: emulator.json stays small
            try:
                np.savez(out / ESTIMATES_NPZ, **series)
            except OSError as exc:
                if result.record_error is None:
                    raise RecordError(f"cannot write {out / ESTIMATES_NPZ}: "
                                      f"{exc.strerror}") from exc
                with contextlib.suppress(OSError):  # a full disk: the summary goes first
                    (out / ESTIMATES_NPZ).unlink()
                series = {}
        return _emulator_results(sc, spec, out, standalone, result, summary, series, recorder,
                                 applied)


def _emulator_results(sc: Scenario, spec: BusSpec, out: Path, standalone: bool, result: Any,
                      summary: EmulatorSummary, series: dict[str, Any],
                      recorder: StreamRecorder, applied: dict[str, Any]) -> int:
    """emulator.json, and the exit status: under ``drive-hil run`` (which judges) 0 when the
    run finished, 2 when a record could not be written, else 1; alone, its own report."""
    summary["log_file"] = sc.run.log_file
    summary["pid"] = os.getpid()
    summary["log_frames"] = recorder.frame_count
    summary["host_realtime"] = applied
    summary["foreign_modules"] = foreign_modules("emulator")
    # peak resident memory of this process (KiB on Linux): flat whatever the run's length
    summary["peak_rss_mib"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 2)
    write_json(out / EMULATOR_JSON, clean(summary))
    if not standalone:
        if result.record_error is not None:
            return 2  # drive-hil run says it, once
        if result.exit_reason not in ("finished", "interrupted"):  # a node that gives up
            safe = result.safe_state
            why = safe.get("reason") if safe.get("entered") else None
            print(f"drive-hil emulator: stopped: {result.exit_reason}"
                  + (f" ({why})" if why else "") + f" on {spec}", file=sys.stderr)
        return 0 if result.exit_reason == "finished" else 1
    # run alone (a foreign controller on the bus): the emulator's own verdict and report
    from drive_hil.report import build_report

    problems = ([f"rig: interrupted by {signal.Signals(result.interrupted_by).name}"]
                if result.interrupted_by is not None else [])
    _, kept = _finalize_keeping(out, sc, problems)
    if result.record_error is not None:
        problems.insert(0, f"rig: {result.record_error}")
    trace = _load_trace(out)
    emu = json.loads(json.dumps(clean(summary), default=str))
    emu["estimates_series"] = series
    report = build_report(sc, str(spec), emu, None, trace,
                          {"emulator": os.getpid(), "controller": None},
                          result.wall_time_s, problems, controller_expected=False)
    report["log_file"] = str(out / sc.run.log_file)
    report["ended_by"] = result.exit_reason
    report["exit_status"] = exit_status(report, result.interrupted_by)
    disk = result.record_error or kept
    if disk is not None:
        report["exit_status"] = 2
    written = _write_report(out, report)
    if disk is not None:
        print(f"drive-hil: error: {disk_line(disk, written, out)}", file=sys.stderr)
    else:
        print(verdict_line(report, out / REPORT_JSON))
    return int(report["exit_status"])


def verdict_line(report: dict[str, Any], path: Path) -> str:
    """One line for CI logs: the verdict, what failed first and why, where the report is."""
    if report.get("passed"):
        return f"drive-hil: PASS {report.get('scenario')} -> {path}"
    failed = [c["name"] for c in (report.get("criteria") or []) if not c["passed"]]
    why = "; ".join([*(report.get("problems") or [])[:2],
                     *([f"criteria failed: {', '.join(failed)}"] if failed else [])])
    return f"drive-hil: FAIL {report.get('scenario')}: {why} -> {path}"


def run_controller_process(sc: Scenario, spec: BusSpec, out: Path, lan: bool) -> int:
    requested_engine()
    ensure_out(out, sc)
    sc = dataclasses.replace(sc, faults=with_fault_roles(sc.faults, emulator_alone=False))
    applied = host_realtime.apply(sc, "controller")
    link = _link(sc, spec, lan, "controller")
    with Reserve(out, "controller", RESERVE_BYTES["controller"]):
        try:
            node = motors.controller_node(sc, link)
            node.pending_signal = NODE.pending
            pass_start_gate()
            with _node_loop():
                result = node.run()
        finally:
            link.close()
    summary = result.summary()
    summary["pid"] = os.getpid()
    summary["host_realtime"] = applied
    summary["foreign_modules"] = foreign_modules("controller")
    write_json(out / CONTROLLER_JSON, clean(summary))
    if result.exit_reason == "finished":
        return 0
    if result.why and result.exit_reason != "interrupted":  # a node that gives up says why
        print(f"drive-hil controller: stopped: {result.why} on {spec}", file=sys.stderr)
    return 1


def _load_npz(path: Path) -> dict[str, np.ndarray]:
    try:
        with np.load(path) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError):
        return {}


def _load_trace(out: Path) -> TraceSource:
    """trace.npz, read chunk by chunk; the row spool where trace.npz could not be written
    (a full disk); an empty trace where neither is readable."""
    try:
        return NpzTrace(out / TRACE_NPZ)
    except (OSError, ValueError, zipfile.BadZipFile, KeyError):
        pass
    try:
        return SpoolTrace(out / TRACE_SPOOL)
    except (OSError, ValueError):
        return MemoryTrace({"t": np.zeros(0)})


# ----------------------------------------------------------------------------- drive-hil run


def needs_namespace(spec: BusSpec, lan: bool) -> bool:
    """True when udp_multicast is not yet confined to loopback and --lan was not given."""
    if not spec.is_multicast or lan:
        return False
    try:
        check_multicast_confined(spec.channel)
    except LeakRefused:
        return True
    return False


def reexec_in_namespace(argv: list[str], named: str | None = None) -> int:
    """Run this same command again inside a private network namespace; return its status.
    SIGINT and SIGTERM are passed on to it, and its status is ours (128 + N for signal N).
    ``named``: a named namespace (``ip netns``) that others can join while the run goes
    (``ip netns exec NAME python -m can.viewer -i udp_multicast -c GROUP``), made here and
    removed at the end unless it existed before."""
    if os.environ.get(netns.ENV_MARK):
        raise LeakRefused("inside the private namespace, udp_multicast is still not confined")
    env = {**os.environ, netns.ENV_MARK: "1"}
    if named is None:
        netns.probe()
        prefix = netns.unshare_argv()
        created = False
    else:
        created = netns.create_named(named)
        prefix = netns.named_argv(named)
    try:
        return _run_forwarding([*prefix, sys.executable, "-P", "-m", "drive_hil.cli", *argv],
                               env)
    finally:
        if created and named is not None:
            netns.delete_named(named)


def _run_forwarding(cmd: list[str], env: dict[str, str]) -> int:
    proc = subprocess.Popen(cmd, env=env, preexec_fn=_die_with_parent)

    def forward(signum: int, frame: Any) -> None:
        with contextlib.suppress(ProcessLookupError):
            proc.send_signal(signum)

    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, forward)
    try:
        code = proc.wait()
    finally:
        # the run has ended and its status is ours: a signal from now on (a sweep's stop
        # that crossed the run's end) must not turn that status into death by the signal
        for s in (signal.SIGINT, signal.SIGTERM):
            signal.signal(s, signal.SIG_IGN)
    return 128 - code if code < 0 else code


def _node_cmd(role: str, sc: Scenario, spec: BusSpec, out: Path, sets: list[str],
              lan: bool) -> list[str]:
    # -P: the working directory is not on sys.path, so a user's controller.py cannot shadow ours
    cmd = [sys.executable, "-P", "-m", "drive_hil.cli", role, sc.source, "--bus", str(spec),
           "--out", str(out)]
    for s in sets:
        cmd += ["--set", s]
    if lan:
        cmd.append("--lan")
    return cmd


def _describe_exit(role: str, code: int | None) -> str | None:
    side = "rig" if role == "emulator" else "controller"
    why = _exit_text(role, code)
    return None if why is None else f"{side}: {why}"


def _exit_text(role: str, code: int | None) -> str | None:
    if code is None:
        return f"{role} did not exit in time and was killed"
    if code < 0:
        try:
            name = signal.Signals(-code).name
        except ValueError:
            name = str(-code)
        return f"{role} process was killed by {name}"
    if code not in (0, 1):
        return f"{role} process failed with exit status {code}"
    return None


class _Children:
    """The two node processes: signals to ``run`` reach them, and they are always reaped."""

    def __init__(self) -> None:
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self.signum: int | None = None
        self.timed_out = False
        #: the nodes' lines about a record they could not write: run says it once
        self.held: list[str] = []
        #: the nodes' lines on why they stopped: said after the run, unless a full disk was
        #: the reason for everything
        self.stopped: list[str] = []
        self._readers: list[threading.Thread] = []
        #: the start gate (pass_start_gate): per node, the end run reads its "ready" from,
        #: and the end run closes to let it go
        self._ready: dict[str, int] = {}
        self._go: dict[str, int] = {}

    def start(self, role: str, cmd: list[str], env: dict[str, str]) -> None:
        ready_r, ready_w = os.pipe()
        go_r, go_w = os.pipe()
        os.set_blocking(ready_r, False)
        try:
            proc = subprocess.Popen(cmd, env={**env, START_GATE_ENV: f"{ready_w},{go_r}"},
                                    preexec_fn=_node_child, stderr=subprocess.PIPE,
                                    pass_fds=(ready_w, go_r))
        except BaseException:
            for fd in (ready_r, go_w):
                os.close(fd)
            raise
        finally:
            os.close(ready_w)
            os.close(go_r)
        self._ready[role], self._go[role] = ready_r, go_w
        self.procs[role] = proc
        reader = threading.Thread(target=self._forward, args=(proc,), daemon=True)
        reader.start()
        self._readers.append(reader)

    def _forward(self, proc: subprocess.Popen[bytes]) -> None:
        """A node's stderr to run's, as it comes (progress bars too), except its lines about a
        full disk, which are held."""
        assert proc.stderr is not None
        fd, buf, prefix = proc.stderr.fileno(), b"", DISK_LINE.encode()
        held = (prefix, *STOPPED_LINES)  # a part line that may become one of these waits
        while chunk := os.read(fd, 4096):
            buf += chunk
            out = b""
            while b"\n" in buf:
                line, buf = buf.split(b"\n", 1)
                if line.startswith(prefix):
                    self.held.append(line.decode(errors="replace"))
                elif line.startswith(STOPPED_LINES):
                    self.stopped.append(line.decode(errors="replace"))
                else:
                    out += line + b"\n"
            if buf and not any(buf.startswith(h) or h.startswith(buf) for h in held):
                out, buf = out + buf, b""
            if out:
                with contextlib.suppress(OSError):
                    sys.stderr.buffer.write(out)
                    sys.stderr.buffer.flush()
        if buf:
            with contextlib.suppress(OSError):
                sys.stderr.buffer.write(buf)
        proc.stderr.close()

    def join_readers(self) -> None:
        for r in self._readers:
            r.join(timeout=5.0)

    def signal_all(self, signum: int) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    p.send_signal(signum)

    def on_signal(self, signum: int, frame: Any) -> None:
        self.signum = signum
        self.signal_all(signal.SIGTERM if signum == signal.SIGTERM else signal.SIGINT)

    def _watch_gate(self) -> None:
        """Open the start gate once every node is ready or has ended, or on a signal."""
        for role, fd in list(self._ready.items()):
            try:
                os.read(fd, 1)
            except BlockingIOError:
                continue
            os.close(fd)  # said ready (b"r"), or closed without it (it ended)
            del self._ready[role]
        if self.signum is not None or not self._ready:
            self.open_gate()

    def open_gate(self) -> None:
        for role in list(self._go):
            with contextlib.suppress(OSError):
                os.close(self._go.pop(role))

    def close_fds(self) -> None:
        self.open_gate()
        for role in list(self._ready):
            with contextlib.suppress(OSError):
                os.close(self._ready.pop(role))

    def wait(self, deadline: float) -> dict[str, int | None]:
        stop_at: float | None = None
        while True:
            if all(p.poll() is not None for p in self.procs.values()):
                break
            if self._go:
                self._watch_gate()
            now = time.monotonic()
            if self.signum is not None and stop_at is None:
                stop_at = now + GRACE_S
            if stop_at is None and now >= deadline:
                self.timed_out = True
                self.open_gate()
                self.signal_all(signal.SIGTERM)
                stop_at = now + GRACE_S
            if stop_at is not None and now >= stop_at:
                self.signal_all(signal.SIGKILL)
                for p in self.procs.values():
                    p.wait()
                break
            time.sleep(0.02)
        return {r: (None if self.timed_out and p.returncode in (-9, -15) else p.returncode)
                for r, p in self.procs.items()}


def run_scenario(sc: Scenario, spec: BusSpec, out: Path, sets: list[str], lan: bool,
                 plots: bool, progress: bool, wall_timeout_s: float) -> dict[str, Any]:
    """Start both nodes, wait (bounded), merge their outputs; returns the report (its
    ``exit_status`` is what ``drive-hil run`` exits with)."""
    if spec.interface == "virtual":
        raise BusSpecError(
            "the virtual interface connects buses inside one process only; `drive-hil run` "
            "starts two processes: use udp_multicast or socketcan"
        )
    prepare_out(out, sc)
    host_realtime.check(sc)
    requested_engine()  # a wrong DRIVE_HIL_ENGINE is one line before any node starts
    motors.get(sc.motor.kind).check_plant(sc)  # an FMU's mapping, likewise
    # a bus that cannot be opened is the nodes' reason in one line, before any node starts;
    # and an axis another emulator runs on is refused before a node of ours talks on it
    check_axis_free(sc, spec, _link(sc, spec, lan, "emulator"))
    t0 = time.monotonic()
    kids = _Children()
    # run's own handlers stay until its report is written: a signal while it merges (a
    # terminal's Ctrl-C reaches the whole group, at any moment) never loses the report
    old = {s: signal.signal(s, kids.on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        with Reserve(out, "run", RESERVE_BYTES["run"]) as reserve:
            return _run_and_report(sc, spec, out, sets, lan, plots, progress, wall_timeout_s,
                                   kids, t0, reserve)
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def _run_and_report(sc: Scenario, spec: BusSpec, out: Path, sets: list[str], lan: bool,
                    plots: bool, progress: bool, wall_timeout_s: float, kids: _Children,
                    t0: float, reserve: Reserve) -> dict[str, Any]:
    codes = _run_nodes(kids, sc, spec, out, sets, lan, progress, t0 + wall_timeout_s)
    reserve.release()  # the merge and the report take the room held for them
    # a signal from here on came after the run: it is remembered, the verdict stands
    signum = kids.signum
    wall = time.monotonic() - t0
    problems = [why for r, c in codes.items() if (why := _describe_exit(r, c))]
    ended_by = ("interrupted" if signum is not None
                else "wall_timeout" if kids.timed_out else None)
    if kids.timed_out:
        problems.insert(0, f"rig: wall timeout: the run was stopped after {wall_timeout_s:g} s")
    if signum is not None:
        problems.insert(0, f"rig: interrupted by {signal.Signals(signum).name}")
    pids: dict[str, int | None] = {r: proc.pid for r, proc in kids.procs.items()}
    report = _merge(sc, spec, out, plots, wall, pids, problems, ended_by)
    if "failed_side" not in report:
        report["failed_side"] = None if report.get("passed") else failed_side(problems)
    # drive-hil run's own peak resident memory (its merging, report and plots), MiB
    report["run_peak_rss_mib"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                                       1)
    disk = report.get("record_error") or next(iter(kids.held), None)
    if disk is not None:  # one line for the whole run, whichever process hit the full disk
        report["record_error"] = disk.removeprefix(DISK_LINE.removesuffix("cannot write "))
    report["exit_status"] = (2 if signum is None and (2 in codes.values() or disk)
                             else exit_status(report, signum))
    if disk is None:
        for line in kids.stopped:
            print(line, file=sys.stderr)
    report["report_written"] = _write_report(out, report)
    if not report["report_written"] and disk is None:
        raise RecordError(f"cannot write {out / REPORT_JSON}: No space left on device")
    return report


def _run_nodes(kids: _Children, sc: Scenario, spec: BusSpec, out: Path, sets: list[str],
               lan: bool, progress: bool, deadline: float) -> dict[str, int | None]:
    """Both node processes, until they end or the deadline (signals to run reach them
    through ``kids``); nothing outlives this."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    try:
        kids.start("controller", _node_cmd("controller", sc, spec, out, sets, lan), env)
        emu_cmd = _node_cmd("emulator", sc, spec, out, sets, lan)
        if progress:
            emu_cmd.append("--progress")
        kids.start("emulator", emu_cmd, env)
        codes = kids.wait(deadline)
    finally:
        kids.signal_all(signal.SIGKILL)  # nothing outlives run, whatever happened
        for proc in kids.procs.values():
            proc.wait()
        kids.close_fds()
        kids.join_readers()
    return codes


def _merge(sc: Scenario, spec: BusSpec, out: Path, plots: bool, wall: float,
           pids: dict[str, int | None], problems: list[str], ended_by: str | None
           ) -> dict[str, Any]:
    """The nodes' outputs merged: the log and trace.npz from the spools, the report (a
    minimal one when the emulator wrote nothing), the plots."""
    from drive_hil.report import build_report

    log_frames, disk = _finalize_keeping(out, sc, problems)
    # the nodes' own files, written by drive-hil's node processes: their shape is the
    # summaries' (drive_hil.summaries)
    emu = cast("EmulatorSummary | None", _read_json(out / EMULATOR_JSON))
    ctrl = cast("ControllerSummary | None", _read_json(out / CONTROLLER_JSON))
    trace = _load_trace(out)
    if emu is None:
        problems.append("rig: the emulator wrote no results"
                        + (" (its frames and trace up to the end are kept)" if log_frames
                           else ""))
        return {"scenario": sc.name, "passed": False, "problems": problems,
                "ended_by": ended_by or "emulator_failed", "processes": pids, "cycles": None,
                "log_frames": log_frames, "log_file": str(out / sc.run.log_file),
                "record_error": disk}
    if emu.get("record_error"):  # it says why it exited 2
        problems[:] = [f"rig: {emu['record_error']}",
                       *(p for p in problems if p != _describe_exit("emulator", 2))]
        disk = emu["record_error"]
    emu["estimates_series"] = _load_npz(out / ESTIMATES_NPZ)
    report = build_report(sc, str(spec), emu, ctrl, trace, pids, wall, problems)
    report["ended_by"] = ended_by or emu.get("exit_reason")
    report["log_file"] = str(out / sc.run.log_file)
    report["log_frames"] = log_frames  # what the log holds (None: no log was written)
    report["record_error"] = disk
    if disk is not None:
        return report  # no plots on a full disk: the report comes first
    if plots and trace.size:
        from drive_hil.plots import write_plots

        report["plots"] = [str(p) for p in write_plots(sc, trace, out,
                                                       emu.get("estimates_series"))]
    return report


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


__all__ = ["Interrupted", "run_controller_process", "run_emulator_process", "run_scenario",
           "write_json"]
