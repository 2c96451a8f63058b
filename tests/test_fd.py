"""The CAN FD wire contract (issue 18): dbc/drive_fd.dbc, both nodes, the recording,
analyze and wcrt."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import can
import cantools
import numpy as np
import pytest

from drive_hil.analysis.bits import fd_worst_case_bits, frame_bits
from drive_hil.analysis.wcrt import frame_time_s
from drive_hil.api import load, run_in_process
from drive_hil.errors import ConfigError
from drive_hil.host import netns
from drive_hil.wire.protocol import Protocol, default_dbc_path

from .helpers import run_nodes

DRIVE_HIL = Path(sys.executable).parent / "drive-hil"
SHORT = ["run.duration_s=0.3"]


def test_the_fd_contract_is_fd_frames_with_e2e_over_the_whole_payload() -> None:
    db = cantools.database.load_file(default_dbc_path("fd"), strict=True)
    frames = {m.name: m for m in db.messages}
    assert set(frames) == {"SensorSample", "VoltageCommand", "EmulatorStatus",
                           "EmulatorTiming", "ControllerEstimates", "DriveRequest"}
    assert all(m.is_fd for m in db.messages)
    assert frames["SensorSample"].length == 20 and frames["VoltageCommand"].length == 12
    p = Protocol(3, frame_format="fd")
    assert p.fd and p.encoder is p.currents and p.encoder.frame_id == 0x203
    data = p.encoder.pack(5, 17, 1.0, 12.5, 0, 3.0, -1.5, -1.5, 300.0, 0.25)
    assert len(data) == 20
    status, values = p.encoder.check(bytes(data))
    assert status == "ok" and values is not None
    # the CRC covers the last byte too: flip it and the frame is refused
    bad = bytearray(data)
    bad[19] ^= 0x01
    assert p.encoder.check(bytes(bad))[0] == "wrong_crc"
    # cantools decodes what the compiled codec wrote
    decoded = frames["SensorSample"].decode(bytes(data))
    assert decoded["SampleTime"] == pytest.approx(0.25) and decoded["Current_b"] == -1.5


def test_the_seed_on_fd_gives_the_classic_estimates_with_two_frames_per_sample() -> None:
    classic = run_in_process("pmsm_seed", overrides=SHORT)
    fd = run_in_process("pmsm_seed_fd", overrides=SHORT)
    assert fd.passed, (fd.failed_criteria, fd.problems)
    # the same signals at the same resolutions: the same control, sample for sample
    for name, est in classic["estimates"].items():
        assert fd["estimates"][name]["final"] == est["final"]
    assert fd["tracking"] == classic["tracking"]
    # one sensor frame per sample instead of two (besides a few status and start-up frames)
    sent_classic, sent_fd = classic["emulator"]["frames"]["tx"], fd["emulator"]["frames"]["tx"]
    assert abs((sent_classic - sent_fd) - fd.cycles) <= 0.01 * fd.cycles
    assert fd["provenance"]["dbc"] == "drive_fd.dbc"


def test_a_sensor_fault_on_fd_is_injected_and_detected() -> None:
    sc = load("pmsm_seed_fd", [*SHORT, 'faults=[{kind="drop", target="sensor", '
                               'probability=0.05, start_s=0.05, end_s=0.25}]'])
    _, e, c = run_nodes(sc, [], "fd-faults")
    from drive_hil.faults import fault_table

    (entry,) = fault_table(sc.faults, e.summary(), c.summary())
    assert entry["injected"] > 20
    assert entry["detected"] == entry["injected"]  # each lost SensorSample seen by E2E


def test_fault_targets_must_exist_in_the_wire_contract() -> None:
    with pytest.raises(ConfigError, match="target EncoderSample is not a frame of the fd"):
        load("pmsm_seed_fd", ['faults=[{kind="drop", target="EncoderSample"}]'])
    with pytest.raises(ConfigError, match="target SensorSample is not a frame of the classic"):
        load("pmsm_seed", ['faults=[{kind="drop", target="SensorSample"}]'])


def test_a_classic_node_counts_fd_frames_as_foreign_and_an_fd_node_takes_them() -> None:
    classic = run_in_process("pmsm_seed", overrides=["run.duration_s=0.01"])
    assert classic["controller"]["rx_rejected"]["unknown_id"] == 0
    bus_a = can.Bus(interface="virtual", channel="fd-foreign")
    bus_b = can.Bus(interface="virtual", channel="fd-foreign")
    try:
        from drive_hil.controller.node import ControllerNode
        from drive_hil.motors import get

        sc = load("pmsm_seed", ["run.duration_s=0.01", "run.peer_timeout_s=0.3"])
        node = ControllerNode(sc, bus_b, get("pmsm").make_stage(sc))
        p = Protocol(0)
        data = p.encoder.pack(0, 0, 0.0, 0.0, 0)
        bus_a.send(can.Message(arbitration_id=p.encoder.frame_id, data=data, is_fd=True,
                               is_extended_id=False))
        res = node.run()
    finally:
        bus_a.shutdown()
        bus_b.shutdown()
    assert res.rx_rejected["unknown_id"] == 1 and res.samples == 0


def test_wcrt_counts_the_data_phase_at_its_own_bitrate() -> None:
    nominal, data = fd_worst_case_bits(20)
    assert frame_time_s(20, 1e6, fd=True, data_bitrate=5e6) == pytest.approx(
        nominal / 1e6 + data / 5e6)
    # the exact length of a real frame never exceeds the worst case, in either phase
    rows = np.frombuffer(bytes(range(20)), dtype=np.uint8)[None, :]
    slow, fast = frame_bits(np.array([0x200]), rows, fd=True)
    assert slow[0] <= nominal and fast[0] <= data


def _wcrt(*args: str) -> dict:
    r = subprocess.run([str(DRIVE_HIL), "wcrt", "--json", *args], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode in (0, 1), r.stderr
    out: dict = json.loads(r.stdout)
    return out


def test_wcrt_reads_the_frame_format_and_bitrates_from_the_scenario() -> None:
    seed = _wcrt("--scenario", "pmsm_seed_fd")
    assert seed["frame_format"] == "fd" and seed["data_bitrate"] == 5e6
    assert set(seed["messages"]) >= {"SensorSample", "VoltageCommand"}
    assert "PhaseCurrents" not in seed["messages"]
    assert seed["schedulable"] is False and seed["utilization"] > 1.0  # 0.1 ms: too much
    faster = _wcrt("--scenario", "pmsm_seed_fd", "--data-bitrate", "8000000")
    assert faster["utilization"] < seed["utilization"]
    rt = _wcrt("--scenario", "pmsm_realtime_fd")
    assert rt["schedulable"] is True
    assert rt["messages"]["SensorSample"]["wcrt_s"] < 0.5 * 5e-4  # margin: under half
    classic = _wcrt("--scenario", "pmsm_realtime")
    assert classic["schedulable"] is False  # the same loop on classic 1 Mbit/s


@pytest.mark.netns
@pytest.mark.skipif(not netns.available(), reason="no private network namespace")
def test_two_processes_on_fd_record_fd_frames_that_cantools_and_analyze_read(
        tmp_path: Path) -> None:
    out = tmp_path / "run"
    r = subprocess.run([str(DRIVE_HIL), "run", "pmsm_seed_fd", "--out", str(out), "--no-plots",
                        "--quiet", "--set", "run.duration_s=0.3"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    db = cantools.database.load_file(default_dbc_path("fd"))
    sensor = db.get_message_by_name("SensorSample")
    fd_frames = 0
    with can.LogReader(str(out / "frames.blf")) as log:
        for m in log:
            if m.arbitration_id == sensor.frame_id:
                assert m.is_fd and m.bitrate_switch and len(m.data) == 20
                fd_frames += 1
                last = db.decode_message(m.arbitration_id, bytes(m.data))
    assert fd_frames >= 3000
    assert last["DcLinkVoltage"] == pytest.approx(300.0)
    a = subprocess.run([str(DRIVE_HIL), "analyze", str(out / "frames.blf"), "--json",
                        "--cycle-us", "100", "--data-bitrate", "5000000",
                        "--fail-on", "e2e_errors>0"], capture_output=True, text=True,
                       timeout=120)
    assert a.returncode == 0, a.stderr
    res = json.loads(a.stdout)  # the FD DBC was picked for a log with FD frames
    assert res["messages"]["SensorSample"]["count"] == fd_frames
    assert res["messages"]["SensorSample"]["signals"]["SampleTime"]["max"] > 0.29
    assert res["latency_us"]["count"] >= 3000
