"""drive-hil analyze on logs with known timing, in every format, including foreign ones."""

from __future__ import annotations

import json
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drive_hil.analysis.analyze import _e2e_states, analyze, e2e_p01_crc
from drive_hil.analysis.bits import frame_bits
from drive_hil.analysis.logs import read_log
from drive_hil.wire.e2e import E2EReceiver, crc_ok
from drive_hil.wire.protocol import Protocol, load_database

DB = load_database()
P = Protocol(0)
T0 = 1_700_000_000.0


@settings(max_examples=200)
@given(st.binary(min_size=8, max_size=8), st.integers(0, 0x7FF))
def test_vectorized_crc_equals_autosar_e2e(payload: bytes, data_id: int) -> None:
    data = bytearray(payload)
    if data[1] & 0x0F == 0x0F:  # counter 15 is invalid in profile 1: the check refuses it
        data[1] &= 0xFE
    ours = int(e2e_p01_crc(np.frombuffer(bytes(data), dtype=np.uint8)[None, :],
                           np.array([data_id]))[0])
    data[0] = ours
    assert crc_ok(data, data_id)


@settings(max_examples=200)
@given(st.lists(st.tuples(st.integers(0, 14), st.booleans()), min_size=1, max_size=60))
def test_vectorized_e2e_states_equal_the_receiver(frames: list[tuple[int, bool]]) -> None:
    rx = E2EReceiver(max_delta_counter=3)
    for c, ok in frames:
        rx.check(c, ok)
    got = _e2e_states(np.array([c for c, _ in frames]), np.array([ok for _, ok in frames]))
    want = rx.summary()
    for k in ("OK", "REPEATED", "OKSOMELOST", "WRONGSEQUENCE", "WRONGCRC"):
        assert got[k] == want[k], k


def synthetic_frames(n: int = 200, period: float = 1e-3, latency: float = 150e-6,
                     late_every: int = 50) -> list[can.Message]:
    """n samples: encoder, currents, then the answering command after ``latency`` (every
    ``late_every``-th one 3 periods late)."""
    msgs = []
    for k in range(n):
        t = T0 + k * period
        enc = P.encoder.pack(k % 15, k % 4096, 1.0, 2.0, 0)
        cur = P.currents.pack(k % 15, k % 16, 0.5, -0.25, -0.25)
        lat = 3 * period if (late_every and k % late_every == late_every - 1) else latency
        cmd = P.command.pack(k % 15, k % 4096, 10.0, -5.0, -5.0, 1)
        msgs += [can.Message(timestamp=t, arbitration_id=P.encoder.frame_id, data=enc,
                             is_extended_id=False),
                 can.Message(timestamp=t + 20e-6, arbitration_id=P.currents.frame_id, data=cur,
                             is_extended_id=False),
                 can.Message(timestamp=t + 20e-6 + lat, arbitration_id=P.command.frame_id,
                             data=cmd, is_extended_id=False)]
    msgs.append(can.Message(timestamp=T0 + 0.05, arbitration_id=0x555, data=b"\x01\x02",
                            is_extended_id=False))
    return sorted(msgs, key=lambda m: m.timestamp)


@pytest.mark.parametrize("suffix", [".blf", ".asc", ".log", ".csv", ".mf4"])
def test_known_timing_in_every_format(tmp_path: Path, suffix: str) -> None:
    if suffix == ".mf4":
        pytest.importorskip("asammdf")
    path = tmp_path / f"x{suffix}"
    with can.Logger(str(path)) as log:
        for m in synthetic_frames():
            log.on_message_received(m)
    res = analyze(read_log(path), DB, 1_000_000, cycle_override_s=1e-3)
    assert res["frames"] == 601
    enc = res["messages"]["EncoderSample"]
    assert enc["count"] == 200
    assert enc["cycle_time_s"]["mean"] == pytest.approx(1e-3, rel=1e-3)
    assert enc["cycle_violations"] == 0 and enc["e2e"]["OK"] == 200
    cmd = res["messages"]["VoltageCommand"]
    assert cmd["e2e"]["WRONGCRC"] == 0
    assert cmd["signals"]["Voltage_a"]["min"] == pytest.approx(10.0)
    lat = res["latency_us"]
    assert lat["count"] == 200
    assert lat["p50"] == pytest.approx(150.0, abs=2.0)
    assert lat["max"] == pytest.approx(3000.0, abs=2.0)
    assert res["deadline_misses"] == 4  # the 4 late ones of 200
    assert res["unknown_ids"] == {"0x555": 1}


def test_bus_load_counts_every_actual_bit(tmp_path: Path) -> None:
    msgs = synthetic_frames(100, late_every=0)
    path = tmp_path / "x.blf"
    with can.Logger(str(path)) as log:
        for m in msgs:
            log.on_message_received(m)
    res = analyze(read_log(path), DB, 500_000)
    total = 0
    for m in msgs:
        bits, _ = frame_bits(np.array([m.arbitration_id]),
                             np.frombuffer(bytes(m.data), dtype=np.uint8)[None, :])
        total += int(bits[0])
    duration = msgs[-1].timestamp - msgs[0].timestamp
    assert res["bus_load"]["exact"] == pytest.approx(total / (500_000 * duration), rel=1e-9)
    assert res["bus_load"]["nominal"] < res["bus_load"]["exact"] < res["bus_load"]["worst_case"]


def test_foreign_candump_and_asc_logs(tmp_path: Path) -> None:
    """Logs as can-utils' candump -L and a Vector tool write them, typed by hand."""
    rows = []
    for k in range(10):
        d = P.encoder.pack(k % 15, k, 0.5, 1.0, 0).hex().upper()
        rows.append((T0 + k * 1e-4, "200", d))
    cd = tmp_path / "candump.log"
    cd.write_text("".join(f"({t:.6f}) vcan0 {i}#{d}\n" for t, i, d in rows))
    asc = tmp_path / "tool.asc"
    lines = ["date Sun Dec 13 08:00:00.000 am 2026", "base hex  timestamps absolute",
             "internal events logged", "Begin Triggerblock Sun Dec 13 08:00:00.000 am 2026",
             "   0.000000 Start of measurement"]
    for t, i, d in rows:
        data = " ".join(d[j:j + 2] for j in range(0, 16, 2))
        lines.append(f"   {t - T0:.6f} 1  {i}             Rx   d 8 {data}")
    lines.append("End TriggerBlock")
    asc.write_text("\n".join(lines) + "\n")
    for path in (cd, asc):
        res = analyze(read_log(path), DB, 1_000_000)
        e = res["messages"]["EncoderSample"]
        assert e["count"] == 10 and e["e2e"]["OK"] == 10, path
        assert e["cycle_time_s"]["mean"] == pytest.approx(1e-4, rel=1e-3), path


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "drive_hil.cli", *args], capture_output=True,
                          text=True, timeout=120)


def test_analyze_and_wcrt_cli_json(tmp_path: Path) -> None:
    path = tmp_path / "x.blf"
    with can.Logger(str(path)) as log:
        for m in synthetic_frames():
            log.on_message_received(m)
    r = _cli("analyze", str(path), "--json", "--cycle-us", "1000", "--wcrt", "--out",
             str(tmp_path / "out"))
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)
    for key in ("frames", "duration_s", "bitrate", "bus_load", "messages", "latency_us",
                "deadline_misses"):
        assert key in res
    assert set(res["bus_load"]) >= {"exact", "nominal", "worst_case"}
    m = res["messages"]["EncoderSample"]
    assert set(m["cycle_time_s"]) >= {"mean", "std", "min", "max", "p99"}
    assert "cycle_violations" in m and "bound_s" in m["wcrt"]
    for f in ("latency_histogram.png", "cycle_times.png", "bus_load.png", "summary.md"):
        assert (tmp_path / "out" / f).stat().st_size > 100
    r = _cli("wcrt", "--json", "--bitrate", "1000000")
    w = json.loads(r.stdout)
    assert r.returncode == 1 and w["schedulable"] is False  # 0.1 ms on 1 Mbit/s: too much
    for key in ("bitrate", "utilization", "schedulable", "messages"):
        assert key in w
    assert set(w["messages"]["VoltageCommand"]) >= {"id", "dlc", "period_s", "jitter_s",
                                                    "c_s", "wcrt_s"}


@pytest.mark.parametrize("args", [["analyze", "/nonexistent.blf"],
                                  ["analyze", "pyproject.toml"],
                                  ["wcrt", "--axes", "9"]])
def test_analysis_cli_user_errors(args: list[str]) -> None:
    r = _cli(*args)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr


def _write(path: Path, msgs: list[can.Message]) -> Path:
    with can.Logger(str(path)) as log:
        for m in msgs:
            log.on_message_received(m)
    return path


def test_answers_to_queued_offers_of_one_sample_count_once(tmp_path: Path) -> None:
    """Lockstep on simulated time: a slow controller start leaves four offers of sample 0 at
    t = 0; it answers all four, the last one after sample 1 is out. Only the first answer is
    sample 0's latency; the other three are duplicates, not deadline misses. A genuinely late
    first answer still counts."""
    dt = 100e-6

    def frames(late_first_answer_of: int | None) -> list[can.Message]:
        msgs = []

        def offer(t: float, k: int, counter: int) -> None:
            msgs.append(can.Message(timestamp=t, arbitration_id=P.encoder.frame_id,
                                    data=P.encoder.pack(counter, k, 1.0, 2.0, 0),
                                    is_extended_id=False))
            msgs.append(can.Message(timestamp=t, arbitration_id=P.currents.frame_id,
                                    data=P.currents.pack(counter, k % 16, 0.5, -0.25, -0.25),
                                    is_extended_id=False))

        def answer(t: float, k: int, counter: int) -> None:
            msgs.append(can.Message(timestamp=t, arbitration_id=P.command.frame_id,
                                    data=P.command.pack(counter, k, 1.0, 0.0, 0.0, 1),
                                    is_extended_id=False))

        for c in range(4):
            offer(0.0, 0, c)
        answer(dt / 2, 0, 0)
        answer(dt / 2, 0, 1)
        answer(dt / 2, 0, 2)
        for k in range(1, 20):
            offer(k * dt, k, (3 + k) % 15)
            if k == 1:
                answer(k * dt + dt / 2, 0, 3)  # the last queued offer's answer, one step on
            late = 3 * dt if k == late_first_answer_of else 0.0
            answer(k * dt + dt / 2 + late, k, (3 + k) % 15)
        return sorted(msgs, key=lambda m: m.timestamp)

    def run(msgs: list[can.Message]) -> dict:
        path = _write(tmp_path / "x.blf", msgs)
        return analyze(read_log(path), DB, 1_000_000, cycle_override_s=dt)

    clean = run(frames(None))
    assert clean["latency_us"]["count"] == 20
    assert clean["latency_us"]["max"] == pytest.approx(50.0)
    assert clean["duplicate_answers"] == 3 and clean["deadline_misses"] == 0
    late = run(frames(7))
    assert late["deadline_misses"] == 1 and late["duplicate_answers"] == 3


def test_fail_on_thresholds_fail_a_log_with_misses(tmp_path: Path) -> None:
    path = _write(tmp_path / "x.blf", synthetic_frames())  # 4 of 200 commands late
    args = ["analyze", str(path), "--cycle-us", "1000", "--json"]
    junit = tmp_path / "analyze.xml"
    r = _cli(*args, "--fail-on", "deadline_misses>0", "--fail-on", "bus_load>0.99",
             "--junit", str(junit))
    assert r.returncode == 1, r.stderr
    assert "deadline_misses>0: deadline_misses is 4" in r.stderr
    # one JUnit testcase per threshold, the crossed one failed with its value
    (suite,) = ET.parse(junit).getroot().findall("testsuite")
    cases = {c.get("name"): c for c in suite.findall("testcase")}
    assert list(cases) == ["deadline_misses>0", "bus_load>0.99"]
    assert cases["deadline_misses>0"].find("failure").get("message") == (
        "deadline_misses>0: deadline_misses is 4")
    assert cases["bus_load>0.99"].find("failure") is None
    assert suite.get("tests") == "2" and suite.get("failures") == "1"
    assert "bus_load" not in r.stderr  # a threshold not crossed says nothing
    res = json.loads(r.stdout)
    assert res["fail_on"]["crossed"] == ["deadline_misses>0: deadline_misses is 4"]
    ok = _cli(*args, "--fail-on", "deadline_misses>4", "--fail-on", "wrong_length>0")
    assert ok.returncode == 0, ok.stderr
    clean = _write(tmp_path / "clean.blf", synthetic_frames(late_every=0))
    assert _cli("analyze", str(clean), "--cycle-us", "1000",
                "--fail-on", "deadline_misses>0").returncode == 0
    bad = _cli(*args, "--fail-on", "deadline_misses=>0")
    assert bad.returncode == 2 and "expected METRIC OP VALUE" in bad.stderr


def test_a_metric_the_log_cannot_give_fails_rather_than_passes(tmp_path: Path) -> None:
    only_sensors = [m for m in synthetic_frames(20) if m.arbitration_id != P.command.frame_id]
    path = _write(tmp_path / "x.asc", only_sensors)
    r = _cli("analyze", str(path), "--fail-on", "latency_p99_us>500")
    assert r.returncode == 1 and "latency_p99_us has no value" in r.stderr


def test_one_frame_gives_strict_json_and_an_empty_log_is_refused(tmp_path: Path) -> None:
    one = _write(tmp_path / "one.blf", synthetic_frames(1)[:1])
    r = _cli("analyze", str(one), "--json")
    assert r.returncode == 0, r.stderr
    assert "NaN" not in r.stdout and "Infinity" not in r.stdout
    res = json.loads(r.stdout)
    assert res["frames"] == 1 and res["bus_load"]["exact"] is None
    empty = tmp_path / "empty.asc"
    empty.write_text("")
    e = _cli("analyze", str(empty))
    assert e.returncode == 2 and "holds no frames" in e.stderr


def test_a_corrupt_blf_is_one_line(tmp_path: Path) -> None:
    good = _write(tmp_path / "good.blf", synthetic_frames(50))
    for name, data in (("garbage.blf", b"garbage"), ("cut.blf", good.read_bytes()[:200]),
                       ("doubled.blf", good.read_bytes() * 2)):
        (tmp_path / name).write_bytes(data)
        r = _cli("analyze", str(tmp_path / name))
        assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
        (line,) = r.stderr.strip().splitlines()
        assert line.rsplit(": ", 1)[-1].strip(), line  # every error line has its reason


def test_a_blf_cut_in_half_is_analysed_with_a_warning_or_refused_with_strict(
        tmp_path: Path) -> None:
    good = _write(tmp_path / "good.blf", synthetic_frames(2000, late_every=0))
    data = good.read_bytes()
    cut = tmp_path / "cut.blf"
    cut.write_bytes(data[:len(data) // 2])
    whole = json.loads(_cli("analyze", str(good), "--json").stdout)
    assert whole["truncated"] is None
    r = _cli("analyze", str(cut), "--json")
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)
    assert 0 < res["frames"] < whole["frames"]
    (line,) = r.stderr.strip().splitlines()
    assert line.startswith("drive-hil: analyze: warning: ") and "is cut short" in line
    assert res["truncated"] and f"read {res['frames']} frames" in res["truncated"]
    strict = _cli("analyze", str(cut), "--strict")
    assert strict.returncode == 2 and "cut short" in strict.stderr and "(--strict)" in strict.stderr


def test_the_partial_last_window_is_divided_by_its_own_length(tmp_path: Path) -> None:
    # 0.25 s of a constant 1 kHz frame stream: two full 100 ms windows and a half one, all
    # at the same load; a full-width divisor would show the half window at half the load
    msgs = [can.Message(timestamp=T0 + k * 1e-3, arbitration_id=0x555, data=bytes(8),
                        is_extended_id=False) for k in range(251)]
    res = analyze(read_log(_write(tmp_path / "x.blf", msgs)), DB, 500_000)
    w = res["bus_load_windows"]
    assert w["width_s"][-1] == pytest.approx(0.05, abs=1e-6)  # BLF stamps: 10 ns steps
    loads = w["load"]
    assert len(loads) == 3
    assert loads[2] == pytest.approx(loads[0], rel=0.05)
    assert res["bus_load"]["max_window"] == pytest.approx(max(loads[:2]))


@pytest.mark.netns
def test_a_lockstep_log_is_on_simulated_time_and_analyzes_clean(tmp_path: Path) -> None:
    from drive_hil.host import netns

    if not netns.available():
        pytest.skip("no private network namespace")
    import subprocess
    import sys

    import can

    root = Path(__file__).resolve().parent.parent
    r = subprocess.run([sys.executable, "-m", "drive_hil.cli", "run", "pmsm_seed", "--out",
                        str(tmp_path), "--no-plots", "--quiet"], cwd=root, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    stamps = [m.timestamp for m in can.BLFReader(str(tmp_path / "frames.blf"))]
    assert stamps[0] == 0.0 and 0.4999 <= stamps[-1] <= 0.5  # 0.5 s simulated, not wall time
    a = subprocess.run([sys.executable, "-m", "drive_hil.cli", "analyze",
                        str(tmp_path / "frames.blf"), "--cycle-us", "100", "--json"], cwd=root,
                       capture_output=True, text=True, timeout=300)
    res = json.loads(a.stdout)
    assert res["run_mode"] == "lockstep" and res["clock"] == "simulated"
    assert res["deadline_misses"] == 0
    for name in ("EncoderSample", "PhaseCurrents"):  # periodic, but for the start-up offers
        m = res["messages"][name]  # of sample 0, all at t = 0 (a slow controller's start)
        assert m["cycle_violations"] <= m["count"] - 5000, (name, m["count"])
