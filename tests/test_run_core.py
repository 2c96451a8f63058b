"""The run core (issue 13): any datagram is counted, never fatal; whatever ends a run leaves
its records and a report that says why; lockstep never depends on the host; a real-time
emulator that is late does not blame the controller; a second sender is named."""

from __future__ import annotations

import json
import subprocess
import sys
from collections import Counter
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest

from drive_hil.host import netns

from .helpers import skip_if_the_rig_overran

ROOT = Path(__file__).resolve().parent.parent
needs_netns = pytest.mark.skipif(not netns.available(), reason="no private network namespace")


def inside(case: str, out: Path, *args: str, timeout: float = 400) -> dict[str, Any]:
    r = subprocess.run([*netns.unshare_argv(), sys.executable, "-m", "tests.netns_runs", case,
                        str(out), *args], capture_output=True, text=True, timeout=timeout,
                       cwd=ROOT)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


def report(out: Path) -> dict[str, Any]:
    return json.loads((out / "report.json").read_text())


def blf_frames(path: Path) -> int:
    return sum(1 for _ in can.BLFReader(str(path)))


@pytest.mark.netns
@needs_netns
def test_garbage_datagrams_are_counted_and_the_run_passes(tmp_path: Path) -> None:
    res = inside("garbage", tmp_path)
    assert res["exit"] == 0, res["stderr"]
    rep = report(tmp_path)
    assert rep["passed"], rep["problems"]
    # each node received each datagram that is not a frame, counted it and went on
    assert rep["emulator"]["link"]["bad_datagrams"] == res["sent"]
    assert rep["controller"]["link"]["bad_datagrams"] == res["sent"]


@pytest.mark.netns
@needs_netns
def test_python_can_logger_on_the_group_records_every_frame(tmp_path: Path) -> None:
    res = inside("logger", tmp_path)
    skip_if_the_rig_overran(report(tmp_path / "run"))  # a stalled host: the rig's line
    assert res["exit"] in (0, 1)  # the verdict of a short real-time run is not the point
    # every frame of the emulator's log (its own and the controller's) is in the logger's; the
    # logger may also hold the controller's last answers, sent after the emulator had closed
    def frames(reader: Any) -> Counter[tuple[int, bytes]]:
        return Counter((m.arbitration_id, bytes(m.data)) for m in reader)

    ours = frames(can.BLFReader(str(tmp_path / "run" / "frames.blf")))
    theirs = frames(can.ASCReader(str(tmp_path / "logger.asc")))
    assert sum(ours.values()) > 2500 and not ours - theirs
    controller_ids = {0x100, 0x110, 0x300}
    assert {fid for fid, _ in theirs - ours} <= controller_ids


@pytest.mark.netns
@needs_netns
# a wall timeout is the run's own limit, not a verdict on the controller: the rig's (exit 3)
@pytest.mark.parametrize(("sig", "status"), [("SIGINT", 130), ("SIGTERM", 143),
                                             ("timeout", 3)])
def test_a_stopped_run_keeps_its_records_and_says_why(tmp_path: Path, sig: str,
                                                      status: int) -> None:
    res = inside("stop", tmp_path, sig)
    assert res["exit"] == status, res["stderr"]
    assert res["orphans"] == []  # no node outlives run
    assert "Traceback" not in res["stderr"]
    rep = report(tmp_path)
    assert rep["ended_by"] == ("wall_timeout" if sig == "timeout" else "interrupted")
    assert rep["passed"] is False and rep["cycles"] > 0
    # both nodes stopped by themselves, within run's grace period (5 s; typically well under a
    # second): none had to be killed
    assert not [p for p in rep["problems"] if "killed" in p], rep["problems"]
    assert res["seconds"] < 30.0  # bounded, merging included, on a loaded host too
    if sig != "timeout":
        assert f"rig: interrupted by {sig}" in rep["problems"]
    with np.load(tmp_path / "trace.npz") as z:
        assert z["t"].size == rep["cycles"]
        assert z["omega_ref"].size == z["t"].size  # the speed reference beside the plant
    assert blf_frames(tmp_path / "frames.blf") == rep["emulator"]["log_frames"] > 0
    assert not (tmp_path / "frames.spool").exists()


@pytest.mark.netns
@needs_netns
@pytest.mark.parametrize("role", ["controller", "emulator"])
def test_a_lockstep_peer_stopped_for_2_s_changes_nothing(tmp_path: Path, role: str) -> None:
    res = inside("sigstop", tmp_path, role)
    assert res["exit"] == [0, 0]
    with np.load(tmp_path / "plain" / "trace.npz") as a, \
            np.load(tmp_path / "stopped" / "trace.npz") as b:
        assert a.files == b.files
        for k in a.files:
            assert np.array_equal(a[k], b[k]), k  # bit for bit
    stopped = report(tmp_path / "stopped")
    assert stopped["passed"] and stopped["wall_time_s"] > 2.0
    if role == "controller":  # the emulator offered the waiting sample again, meanwhile
        assert stopped["emulator"]["commands"]["reoffers"] > 0


@pytest.mark.netns
@needs_netns
def test_two_runs_on_one_group_name_the_second_sender(tmp_path: Path) -> None:
    """Started together, both may listen before either talks: then each names the other
    sender; or one finds the other up and refuses (exit 2, no report)."""
    res = inside("two_runs", tmp_path)
    for i, run in enumerate(("a", "b")):
        if res["exit"][i] == 2 and not (tmp_path / run / "report.json").exists():
            continue  # refused: the axis was in use
        rep = report(tmp_path / run)
        assert rep["passed"] is False or 2 in res["exit"]
        if rep["passed"] is False:
            assert any(p.startswith("bus: another sender on axis 0")
                       for p in rep["problems"]), rep["problems"]


@pytest.mark.netns
@needs_netns
def test_a_second_run_on_an_axis_in_use_refuses_and_the_first_goes_on(tmp_path: Path) -> None:
    res = inside("two_runs", tmp_path, "after")
    assert res["exit"] == [130, 2], res  # the first stopped by us once the second had ended
    (line,) = res["stderr_b"].strip().splitlines()
    assert "axis 0 of udp_multicast:239.74.163.2 is in use" in line
    first = report(tmp_path / "a")
    # the first went on undisturbed until it was stopped: its only problems are the stop
    assert first["ended_by"] == "interrupted" and first["cycles"] > 0
    assert first["problems"] and all("interrupted" in p for p in first["problems"]), first[
        "problems"]


def _mount_ns_available() -> bool:
    try:
        r = subprocess.run(["unshare", "-m", "true"], capture_output=True, timeout=20)
    except (OSError, subprocess.TimeoutExpired):
        return False
    return r.returncode == 0


@pytest.mark.netns
@needs_netns
@pytest.mark.skipif(not _mount_ns_available(), reason="no private mount namespace (needs root)")
def _run_on_small_disks(tmp_path: Path, mounts: list[tuple[str, str]],
                        *sets: str) -> tuple[subprocess.CompletedProcess[str], Path]:
    """drive-hil run pmsm_seed with its output (or a part of it) on small tmpfs disks, in a
    private mount namespace; what it left there is copied to the returned folder."""
    out, saved = tmp_path / "out", tmp_path / "saved"
    mount = []
    for sub, size in mounts:
        (out / sub).mkdir(parents=True, exist_ok=True)
        mount.append(f"mount -t tmpfs -o size={size} tmpfs {out / sub}")
    set_args = " ".join(f"--set '{s}'" for s in sets)
    script = (" && ".join(mount) + f" && {sys.executable} -m drive_hil.cli run "
              f"scenarios/pmsm_seed.toml --out {out} --no-plots --quiet {set_args}; rc=$?; "
              f"cp -r {out} {saved}; exit $rc")
    r = subprocess.run(["unshare", "-m", "sh", "-c", script], capture_output=True,
                       text=True, timeout=300, cwd=ROOT)
    return r, saved


def _one_disk_line(r: subprocess.CompletedProcess[str], names: str,
                   saved: Path) -> dict[str, Any]:
    assert r.returncode == 2, r.stdout + r.stderr
    assert "Traceback" not in r.stderr
    (line,) = r.stderr.strip().splitlines()  # one line for the whole run
    assert line.startswith(f"drive-hil: error: cannot write {names}"), line
    assert "No space left on device" in line and "report in " in line
    assert line.endswith("out/report.json)"), line
    report: dict[str, Any] = json.loads((saved / "report.json").read_text())
    from drive_hil.report import VERDICT_KEYS

    assert tuple(report)[:len(VERDICT_KEYS)] == VERDICT_KEYS  # the verdict first
    return report


@pytest.mark.netns
@needs_netns
@pytest.mark.skipif(not _mount_ns_available(), reason="no private mount namespace (needs root)")
def test_a_disk_that_fills_during_the_run_gives_one_line_a_report_and_exit_2(
        tmp_path: Path) -> None:
    r, out = _run_on_small_disks(tmp_path, [("", "400k")], "run.duration_s=5")
    rep = _one_disk_line(r, str(tmp_path / "out"), out)
    assert rep["exit_status"] == 2 and rep["failed_side"] == "rig"
    assert rep["ended_by"] == "record_error"
    assert rep["problems"][0].startswith(f"rig: cannot write {tmp_path / 'out'}")
    assert not any(p.startswith("controller:") for p in rep["problems"])  # not its fault
    emu = json.loads((out / "emulator.json").read_text())
    # stopped early, its results kept (the cycles the trace holds: the Python engine writes
    # its trace in blocks of 512 rows, which may all have been refused)
    assert emu["exit_reason"] == "record_error" and emu["cycles"] < 50_000
    if (out / "frames.blf").exists():  # a log is whole: every frame the spool took
        assert sum(1 for _ in can.BLFReader(str(out / "frames.blf"))) == rep["log_frames"] > 0
    else:
        assert rep["log_frames"] is None and (out / "frames.spool").exists()


@pytest.mark.netns
@needs_netns
@pytest.mark.skipif(not _mount_ns_available(), reason="no private mount namespace (needs root)")
def test_a_disk_that_fills_while_the_log_is_written_keeps_the_frames_and_the_verdict(
        tmp_path: Path) -> None:
    r, out = _run_on_small_disks(tmp_path, [("logs", "64k")], 'run.log_file="logs/frames.asc"')
    rep = _one_disk_line(r, str(tmp_path / "out" / "logs" / "frames.asc"), out)
    assert rep["exit_status"] == 2 and rep["failed_side"] == "rig"
    assert rep["ended_by"] == "finished"
    assert not (out / "logs" / "frames.asc").exists()  # no log that looks whole
    assert (out / "frames.spool").stat().st_size > 0  # the frames stay
    # the measured outcome still stands, from the trace spool
    assert rep["tracking"]["speed_final_error_rpm"] < 1.0


@pytest.mark.netns
@needs_netns
@pytest.mark.skipif(not _mount_ns_available(), reason="no private mount namespace (needs root)")
def test_a_disk_full_before_the_run_is_one_line_before_any_node(tmp_path: Path) -> None:
    r, out = _run_on_small_disks(tmp_path, [("", "8k")])
    assert r.returncode == 2, r.stdout + r.stderr
    (line,) = r.stderr.strip().splitlines()
    assert line.startswith(f"drive-hil: error: cannot write {tmp_path / 'out'}")
    assert "No space" in line
    assert not (out / "emulator.json").exists()


@pytest.mark.parametrize("streamed", [False, True])
def test_a_signal_inside_a_period_counts_the_periods_the_trace_holds(
        tmp_path: Path, streamed: bool) -> None:
    """SIGINT may land while a period integrates, after its trace row was recorded: the
    report's cycles are then the rows the trace holds, not one fewer."""
    import signal
    import threading

    from drive_hil import motors
    from drive_hil.errors import Interrupted
    from drive_hil.records import StreamRecorder, finalize
    from drive_hil.scenario import load_scenario

    sc = load_scenario("pmsm_known", ["run.duration_s=0.1"])
    plant = motors.get("pmsm").make_plant(sc)
    real = plant.stepper

    def stepper() -> Any:
        step, calls = real(), [0]

        def interrupted_on_the_500th(x: Any, u: Any) -> Any:
            calls[0] += 1
            if calls[0] == 500:  # the signal arrives in the middle of this period
                raise Interrupted(signal.SIGINT)
            return step(x, u)
        return interrupted_on_the_500th

    plant.stepper = stepper  # type: ignore[method-assign]
    rec = StreamRecorder(tmp_path, plant.trace_names) if streamed else None
    eb = can.Bus(interface="virtual", channel=f"sig-mid-{streamed}")
    cb = can.Bus(interface="virtual", channel=f"sig-mid-{streamed}")
    try:
        ctrl = motors.controller_node(sc, cb)
        th = threading.Thread(target=ctrl.run, daemon=True)
        th.start()
        emu = motors.emulator_node(sc, eb, plant=plant, **({"recorder": rec} if rec else {}))
        res = emu.run()
        th.join(timeout=30)
    finally:
        eb.shutdown()
        cb.shutdown()
    assert res.exit_reason == "interrupted" and res.cycles == 500
    if rec is not None:
        rec.close()
        finalize(tmp_path, sc.run.log_file)
        with np.load(tmp_path / "trace.npz") as z:
            assert z["t"].size == res.cycles
    else:
        assert res.trace["t"].size == res.cycles


@pytest.mark.netns
@needs_netns
@pytest.mark.slow
def test_group_ctrl_c_at_random_moments_always_gives_a_complete_report(tmp_path: Path) -> None:
    tries = 10
    res = inside("group_sigint", tmp_path, str(tries), timeout=900)
    for i, run in enumerate(res["runs"]):
        assert "Traceback" not in run["stderr"], run["stderr"]
        rep = report(tmp_path / f"run{i}")
        if rep["ended_by"] == "interrupted":
            assert run["exit"] == 130, run
        else:  # the signal came after the run had ended: its verdict stands
            assert rep["ended_by"] == "finished" and run["exit"] == 0, run
        # both nodes' results are in the report, whatever moment the signal hit
        for side in ("emulator", "controller"):
            assert isinstance(rep.get(side), dict) and "cycles" in rep["emulator"], (i, rep)
        assert rep["emulator"]["exit_reason"] in ("interrupted", "finished")
        assert rep["controller"]["exit_reason"] in ("interrupted", "finished")


@pytest.mark.netns
@needs_netns
def test_a_sigkill_of_run_leaves_no_process_after_a_second(tmp_path: Path) -> None:
    res = inside("sigkill_run", tmp_path)
    assert res["children"] >= 1
    assert res["left"] == [], res
