"""For a controller that is not drive-hil's own (issue 15): the DBC with a scenario's true
cycle times, the datasheet of a scenario (describe), evidence in failure reasons."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import cantools
import pytest

DRIVE_HIL = Path(sys.executable).parent / "drive-hil"
ROOT = Path(__file__).resolve().parent.parent


def _cli(*args: str, cwd: Path = ROOT) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(DRIVE_HIL), *args], capture_output=True, text=True, timeout=120,
                          cwd=cwd)


def _cycles(path: Path) -> dict[str, tuple[int, int | None]]:
    db = cantools.database.load_file(str(path), strict=True)
    out = {}
    for m in db.messages:
        attrs = m.dbc.attributes
        ms = attrs["GenMsgCycleTime"].value if "GenMsgCycleTime" in attrs else 0
        us = attrs["GenMsgCycleTimeUs"].value if "GenMsgCycleTimeUs" in attrs else None
        out[m.name] = (ms, us)
    return out


def test_dbc_for_a_2_ms_scenario_says_2_ms_and_for_the_seed_0_plus_100_us(
        tmp_path: Path) -> None:
    seed = _cli("dbc", "--scenario", "pmsm_seed")
    assert seed.returncode == 0 and seed.stdout.startswith("VERSION"), seed.stderr
    (tmp_path / "seed.dbc").write_text(seed.stdout)
    cyc = _cycles(tmp_path / "seed.dbc")
    assert cyc["VoltageCommand"] == (0, 100) and cyc["EncoderSample"] == (0, 100)
    assert cyc["EmulatorStatus"] == (10, 10000)
    db = cantools.database.load_file(str(tmp_path / "seed.dbc"))
    assert not db.get_message_by_name("VoltageCommand").cycle_time  # no wrong 1 ms
    custom = tmp_path / "c.toml"
    custom.write_text('[run]\ncontrol_period_s = 2e-3\nduration_s = 1.0\n'
                      '[motor]\nkind = "pmsm"\n')
    assert _cli("dbc", "--scenario", str(custom), "-o", str(tmp_path / "c.dbc")).returncode == 0
    c = cantools.database.load_file(str(tmp_path / "c.dbc"))
    assert c.get_message_by_name("VoltageCommand").cycle_time == 2
    assert _cycles(tmp_path / "c.dbc")["PhaseCurrents"] == (2, 2000)
    fd = _cli("dbc", "--scenario", "pmsm_realtime_fd", "-o", str(tmp_path / "fd.dbc"))
    assert fd.returncode == 0
    assert _cycles(tmp_path / "fd.dbc")["SensorSample"] == (0, 500)
    # nothing but the cycle times differs from the shipped contract
    shipped = [ln for ln in (ROOT / "dbc" / "drive.dbc").read_text().splitlines()
               if "CycleTime" not in ln]
    assert [ln for ln in (tmp_path / "seed.dbc").read_text().splitlines()
            if "CycleTime" not in ln] == shipped


def test_dbc_set_writes_the_fd_contract_of_a_scenario_variant(tmp_path: Path) -> None:
    fd = _cli("dbc", "--scenario", "pmsm_seed", "--set", 'run.frame_format="fd"', "--set",
              "run.control_period_s=2e-4", "-o", str(tmp_path / "v.dbc"))
    assert fd.returncode == 0, fd.stderr
    cyc = _cycles(tmp_path / "v.dbc")
    assert cyc["SensorSample"] == (0, 200)  # the FD contract, at the variant's period
    bad = _cli("dbc", "--scenario", "pmsm_seed", "--set", "run.nope=1")
    assert bad.returncode == 2 and "unknown key nope in [run]" in bad.stderr
    alone = _cli("dbc", "--set", "run.control_period_s=2e-4")
    assert alone.returncode == 2 and "name one with --scenario" in alone.stderr


def test_a_dbc_that_does_not_parse_is_refused_wherever_it_is_named(tmp_path: Path) -> None:
    garbage = tmp_path / "garbage.dbc"
    garbage.write_text("this is not a DBC\n\x00\x01")
    env = {**os.environ, "DRIVE_HIL_DBC": str(garbage)}
    for args in (["dbc"], ["dbc", "--scenario", "pmsm_seed"]):
        r = subprocess.run([sys.executable, "-m", "drive_hil.cli", *args], capture_output=True,
                           text=True, timeout=120, cwd=ROOT, env=env)
        assert r.returncode == 2 and not r.stdout, (args, r.stdout[:200])
        (line,) = r.stderr.strip().splitlines()
        assert line.startswith(f"drive-hil: error: cannot load DBC {garbage}: "), line
        assert line.split(": ", 3)[-1].strip()  # with its reason


def test_dbc_to_an_unwritable_place_is_one_line(tmp_path: Path) -> None:
    (tmp_path / "afile").write_text("x")
    for scenario in (["--scenario", "pmsm_seed"], []):
        r = _cli("dbc", *scenario, "-o", str(tmp_path / "afile" / "x.dbc"))
        assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    plain = _cli("dbc", "-o", str(tmp_path / "shipped.dbc"))
    assert plain.returncode == 0
    assert (tmp_path / "shipped.dbc").read_text() == (ROOT / "dbc" / "drive.dbc").read_text()


def test_describe_gives_what_a_foreign_controller_needs(tmp_path: Path) -> None:
    import json

    r = _cli("describe", "pmsm_known", "--json", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    sheet = json.loads(r.stdout)
    params = {p["name"]: p for p in sheet["motor"]["parameters"]}
    assert params["r_s"]["value"] == 1.07 and params["r_s"]["unit"] == "ohm"
    assert params["n_p"]["value"] == 4 and params["psi_m"]["unit"] == "Wb"
    assert sheet["inverter"]["v_dc_v"] == 300.0
    assert sheet["inverter"]["command_range_v"] == [-204.8, 204.75]
    assert sheet["sensors"]["encoder_counts_per_turn"] == 65536
    assert sheet["timing"]["frame_periods_s"]["VoltageCommand"] == 1e-4
    conv = sheet["conventions"]
    assert "amplitude-invariant" in conv["transform"] and "d axis" in conv["angle_zero"]
    assert "mechanical" in conv["angle"] and "star point" in conv["voltage_reference"]
    assert sheet["wire_vs_trips"] == []  # every trip lies within what the wire carries
    assert sheet["reference"]["speed_rpm"] == 600.0 and sheet["reference"]["i_d_a"] == 1.0
    text = _cli("describe", "srm_load", cwd=tmp_path)
    assert text.returncode == 0 and "angle_zero: RotorAngle 0 is where phase 1" in text.stdout
    # a trip beyond the wire's range is refused: the controller would see clipped values
    for key, wire in (("plant.max_speed_rpm=6000", "RotorSpeed carries (3129 rpm)"),
                      ("plant.max_current_a=80", "Current_a/b/c carry (65.534 A)")):
        bad = _cli("describe", "pmsm_known", "--set", key, cwd=tmp_path)
        assert bad.returncode == 2 and wire in bad.stderr, bad.stderr
    # so is a DC link whose phase voltages the wire cannot carry, or a run longer than SimTime
    for scenario, key, wire in (
            ("pmsm_known", "plant.v_dc=800", "reach 461.9 V, beyond what Voltage_a/b/c carry"),
            ("pmsm_seed_fd", "plant.v_dc=800", "reach 461.9 V, beyond what Voltage_a/b/c"),
            ("srm_load", "plant.v_dc=300", "reach 300.0 V, beyond what Voltage_a/b/c carry"),
            ("pmsm_known", "run.duration_s=1700", "beyond what SimTime carries (1677.72 s)")):
        bad = _cli("describe", scenario, "--set", key, cwd=tmp_path)
        assert bad.returncode == 2 and wire in bad.stderr, bad.stderr
        assert len(bad.stderr.strip().splitlines()) == 1, bad.stderr
    assert _cli("describe", "pmsm_known", "--set", "plant.v_dc=354", cwd=tmp_path).returncode == 0
    md = _cli("describe", "pmsm_seed", "--markdown", cwd=tmp_path)
    assert md.stdout.startswith("# Datasheet: pmsm (pmsm_seed)")


def test_the_report_carries_the_datasheet_and_a_clipped_sensor_is_a_problem() -> None:
    from drive_hil.api import load, run_in_process
    from drive_hil.wire.protocol import Protocol

    from .helpers import run_nodes

    rep = run_in_process("pmsm_known", overrides=["run.duration_s=0.05",
                                                  "plant.initial_speed_rpm=3300"])
    sat = rep["emulator"]["sensor_saturation"]["RotorSpeed"]
    assert sat["samples"] > 0 and sat["first_at_s"] == 0.0
    # and on the wire: EncoderStatus SATURATED in the clipped sample
    _, e, _ = run_nodes(load("pmsm_known", ["run.duration_s=0.01",
                                            "plant.initial_speed_rpm=3300"]), [], "sat-wire")
    p = Protocol(0)
    first = next(d for _, fid, d, rx in e.frames if fid == p.encoder.frame_id and not rx)
    status = p.encoder.decode_dict(first)["EncoderStatus"]
    assert status == 3 and p.encoder.decode_dict(first)["RotorSpeed"] == 327.67
    assert any(p.startswith("bus: RotorSpeed left the DBC range in") for p in rep.problems)
    assert not rep.passed
    ok = run_in_process("pmsm_known", overrides=["run.duration_s=0.05"])
    assert ok["emulator"]["sensor_saturation"] == {}
    assert ok["datasheet"]["motor"]["kind"] == "pmsm"


def test_a_wrong_crc_on_every_command_is_named_with_its_evidence() -> None:
    from drive_hil.api import run_in_process

    rep = run_in_process("pmsm_known", overrides=[
        "run.duration_s=0.05", "run.startup_timeout_s=0.3", "run.peer_timeout_s=1",
        'faults=[{kind="wrong_crc", target="command"}]'])
    (why,) = [p for p in rep.problems if p.startswith("controller: no controller answered")]
    assert "no controller answered within 0.3 s" in why
    n = rep["emulator"]["rx_counters"]["wrong_crc"]
    assert n > 0 and f"received: {n} frames with a wrong CRC (first " in why


def test_emulator_report_prints_a_one_line_verdict(tmp_path: Path) -> None:
    from drive_hil.host import netns

    if not netns.available():
        import pytest

        pytest.skip("no private network namespace")
    r = subprocess.run([*netns.unshare_argv(), str(DRIVE_HIL), "emulator", "pmsm_known",
                        "--bus", "udp_multicast:239.74.163.2", "--report",
                        "--out", str(tmp_path / "emu"), "--set", "run.startup_timeout_s=0.3"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 1, r.stderr
    (line,) = r.stdout.strip().splitlines()
    assert line.startswith("drive-hil: FAIL pmsm_known: controller: no controller answered")
    assert "nothing received from a controller" in line and "report.json" in line


def test_missed_commands_on_the_wire_never_count_down() -> None:
    """Real time recomputes the final tally of lost commands (late ones are not lost); the
    status frame's saturating counter must not follow it down."""
    import can

    from drive_hil import motors
    from drive_hil.api import load
    from drive_hil.wire.protocol import Protocol

    sc = load("pmsm_known", ["run.duration_s=0.01"])
    bus = can.Bus(interface="virtual", channel="missed-down")
    sink = can.Bus(interface="virtual", channel="missed-down")
    try:
        node = motors.emulator_node(sc, bus)
        p = Protocol(0)
        node.commands_lost = 82
        node._send_status(0.1)
        node.commands_lost = 18  # the end of a real-time run recounts
        node._send_status(0.2)
        values = []
        while (m := sink.recv(0.2)) is not None:
            if m.arbitration_id == p.status.frame_id:
                values.append(p.status.decode_dict(m.data)["MissedCommands"])
    finally:
        bus.shutdown()
        sink.shutdown()
    assert values == [82, 82]


def test_the_period_is_on_the_bus_from_power_up() -> None:
    """EmulatorTiming carries the control period, with every status frame, INIT included:
    a controller that never answers still sees it during the handshake."""
    import can

    from drive_hil import motors
    from drive_hil.api import load
    from drive_hil.wire.protocol import Protocol

    # 0.3 s of INIT: about 15 offers 20 ms apart, of which a stalled host still sends 3
    sc = load("pmsm_known", ["run.duration_s=0.01", "run.startup_timeout_s=0.3",
                             "run.control_period_s=2e-4"])
    bus = can.Bus(interface="virtual", channel="period-on-bus")
    sink = can.Bus(interface="virtual", channel="period-on-bus")
    try:
        res = motors.emulator_node(sc, bus).run()  # nobody answers: INIT until the timeout
        p = Protocol(0)
        timing, states = [], []
        while (m := sink.recv(0.3)) is not None:
            if m.arbitration_id == p.timing.frame_id:
                timing.append(p.timing.decode_dict(m.data))
            elif m.arbitration_id == p.status.frame_id:
                states.append(p.status.decode_dict(m.data)["DriveState"])
    finally:
        bus.shutdown()
        sink.shutdown()
    assert res.exit_reason == "no_controller"
    assert len(timing) >= 3 and states.count(p.drive_state.INIT) >= 3  # periodic in INIT
    assert all(t["ControlPeriod"] == pytest.approx(2e-4) for t in timing)
    assert timing[0]["RunMode"] == p.run_mode.LOCKSTEP


def test_a_controller_at_another_period_is_named() -> None:
    from drive_hil.config import Scenario
    from drive_hil.report import period_problems
    from drive_hil.scenario import load_scenario

    sc: Scenario = load_scenario("pmsm_realtime")
    ctrl = {"emulator_period_s": 1e-3}
    emu = {"timing": {"VoltageCommand": {"frames": 100, "early": 0, "late": 90}}}
    problems = period_problems(sc, emu, ctrl)
    assert problems[0] == ("controller: the emulator announced a control period of 1 ms, "
                           "the controller runs at 0.5 ms")
    assert problems[1].startswith("controller: 90 of 100 command intervals were outside")
    assert period_problems(sc, {"timing": {}}, {"emulator_period_s": 5e-4}) == []


def test_a_live_view_joins_a_running_lockstep_run_by_its_namespace(tmp_path: Path) -> None:
    import os
    import shutil
    import time

    import can
    import pytest

    if os.geteuid() != 0 or not shutil.which("ip"):
        pytest.skip("named network namespaces need root and ip")
    name = f"dhtest{os.getpid()}"
    run = subprocess.Popen([str(DRIVE_HIL), "run", "pmsm_seed", "--netns", name, "--out",
                            str(tmp_path / "run"), "--no-plots", "--quiet",
                            "--set", "run.duration_s=3"],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 30
        while not Path(f"/run/netns/{name}").exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        log = tmp_path / "live.asc"
        # a viewer anybody could start: python-can's logger, inside the run's namespace
        viewer = subprocess.Popen(["ip", "netns", "exec", name, sys.executable, "-m",
                                   "can.logger", "-i", "udp_multicast", "-c",
                                   "239.74.163.2", "-f", str(log)],
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        # the viewer records until the run has ended, however fast or slow the host is
        out, err = run.communicate(timeout=300)
        viewer.send_signal(2)
        viewer.wait(timeout=30)
    finally:
        if run.poll() is None:
            run.kill()
            run.communicate()
    assert run.returncode == 0, out + err
    with can.LogReader(str(log)) as frames:
        ids = [m.arbitration_id for m in frames]
    assert len(ids) > 100 and {0x100, 0x200, 0x210} <= set(ids)
    assert not Path(f"/run/netns/{name}").exists()  # the run removed what it made


def test_netns_is_refused_off_udp_multicast() -> None:
    r = _cli("run", "pmsm_seed", "--netns", "x", "--bus", "socketcan:vcan0")
    assert r.returncode == 2 and "--netns is for udp_multicast" in r.stderr


FAULTY = ["run.duration_s=0.3", "criteria.lost_frames=100000",
          "criteria.speed_final_error_rpm=inf", "criteria.i_d_final_error_a=inf",
          "criteria.speed_rms_error_rpm=inf"]


def _against_a_foreign_controller(fault: str) -> dict:
    from drive_hil.api import load

    from .helpers import against_a_foreign_controller

    sc = load("pmsm_known", [*FAULTY, f"faults=[{fault}]"])
    rep, foreign = against_a_foreign_controller(sc, f"rx-fault-{abs(hash(fault))}")
    assert foreign.wire.injected == {}  # the controller applied nothing
    (entry,) = rep["faults"]
    return dict(entry)


@pytest.mark.parametrize("kind", ["drop", "wrong_crc", "corrupt", "duplicate", "wrong_counter"])
def test_the_emulator_applies_command_faults_on_receive_for_any_controller(kind: str) -> None:
    entry = _against_a_foreign_controller(
        f'{{kind="{kind}", target="command", start_s=0.05, probability=0.1}}')
    assert entry["injected"] > 20, entry
    if kind != "wrong_counter":  # a shifted counter may land within the tolerated jump
        assert entry["detected"] == entry["injected"], entry
    reaction = entry["controller_reaction"]
    # lockstep: the sample whose command was spoiled is offered again and answered
    assert reaction.get("sample_answered", 0) > 0.8 * sum(reaction.values()), reaction


def test_sensor_faults_report_what_the_controller_did() -> None:
    from drive_hil.api import run_in_process

    rep = run_in_process("pmsm_known", overrides=[
        *FAULTY, 'faults=[{kind="wrong_crc", target="sensor", start_s=0.05, '
                 'probability=0.05}]'])
    (entry,) = rep["faults"]
    reaction = entry["controller_reaction"]
    # in lockstep drive-hil's controller ignores a spoiled frame and waits: the emulator
    # offers the sample again, and the genuine one gets its normal answer
    assert reaction == {"normal_answer": sum(reaction.values())} and reaction, reaction
    assert rep["emulator"]["commands"]["reoffers"] >= sum(reaction.values())
    assert rep["emulator"]["commands"]["output_disabled"] == 0
    assert entry["detected"] == entry["injected"] > 0


def test_who_applies_a_command_fault() -> None:
    from drive_hil.errors import ConfigError
    from drive_hil.faults import with_fault_roles
    from drive_hil.scenario import load_scenario

    sc = load_scenario("pmsm_known", ['faults=[{kind="drop", target="command"}, '
                                      '{kind="drop", target="sensor"}]'])
    alone = with_fault_roles(sc.faults, emulator_alone=True)
    assert [f.applied_by for f in alone] == ["emulator", "auto"]  # sensor: the emulator sends
    assert with_fault_roles(sc.faults, emulator_alone=False)[0].applied_by == "sender"
    with pytest.raises(ConfigError, match='applied_by = "emulator" is for command-side'):
        load_scenario("pmsm_known", ['faults=[{kind="drop", target="sensor", '
                                     'applied_by="emulator"}]'])
    with pytest.raises(ConfigError, match="on receive"):
        load_scenario("pmsm_known", ['faults=[{kind="reorder", target="command", '
                                     'applied_by="emulator"}]'])


@pytest.mark.netns
def test_a_controller_written_from_the_docs_passes_and_meets_the_emulators_faults(
        tmp_path: Path) -> None:
    """examples/python_controller: the DBC and `describe --json` only (no identification
    runs), against `drive-hil emulator` alone, with a command drop the emulator applies."""
    from drive_hil.host import netns

    from .helpers import run_example_controller

    if not netns.available():
        pytest.skip("no private network namespace")

    r, rep = run_example_controller(tmp_path, "pmsm_known", [], [
        "--set", 'faults=[{kind="drop", target="command", start_s=0.2, probability=0.02}]',
        "--set", "criteria.lost_frames=1000"])
    assert "ctrl=0 emu=0" in r.stdout, r.stdout + r.stderr
    assert rep["passed"] is True, (rep["criteria"], rep["problems"])
    (fault,) = rep["faults"]
    assert fault["injected"] > 0 and fault["detected"] == fault["injected"]
    assert fault["controller_reaction"].get("sample_answered", 0) > 0


@pytest.mark.parametrize(("page", "scenario"), [("pmsm", "pmsm_known"), ("srm", "srm_trapezoid")])
def test_the_datasheet_pages_are_what_describe_says(page: str, scenario: str) -> None:
    r = _cli("describe", scenario, "--markdown")
    assert r.returncode == 0
    assert (ROOT / "docs" / "datasheets" / f"{page}.md").read_text() == r.stdout, (
        f"regenerate: drive-hil describe {scenario} --markdown > docs/datasheets/{page}.md")


def test_the_receive_fault_link_passes_malformed_commands_through_untouched() -> None:
    """A command of the wrong length reaches the node as it came (to be counted there): a
    fault that edits bytes never meets a payload it cannot hold."""
    import time

    from drive_hil.api import load
    from drive_hil.emulator.rxfaults import FaultyReceiveLink
    from drive_hil.faults import WireFaults
    from drive_hil.wire.protocol import Protocol

    p = Protocol(0)
    sc = load("pmsm_known", ['faults=[{kind="corrupt", target="command", '
                             'applied_by="emulator", byte=7}]'])
    faults = WireFaults(sc.faults, "command", 1, {n: c.frame_id for n, c in p.codecs.items()},
                        on_receive=True)
    good = bytes(p.command.pack(1, 5, 1.0, 2.0, 3.0, 1))
    frames = [(0.0, p.command.frame_id, b"\x01", 0), (0.0, p.command.frame_id, good, 0)]

    class Inner:
        def recv(self, timeout: float | None) -> object:
            return frames.pop(0) if frames else None

    link = FaultyReceiveLink(Inner(), faults, p.command.frame_id,  # type: ignore[arg-type]
                             p.command.length, p.COMMAND, lambda: 0.0, time.monotonic,
                             lambda i, d: None)
    first, second = link.recv(0.1), link.recv(0.1)
    assert first is not None and first[2] == b"\x01"  # untouched, for the node to count
    assert second is not None and second[2] != good  # a well-formed command: corrupted
    assert faults.injected[0] == 1


@pytest.mark.parametrize(("scenario", "sets", "estimates"), [
    ("pmsm_seed", [], True), ("pmsm_known", [], False),
    ("srm_trapezoid", [], False), ("srm_trapezoid", ['controller.update_law="lyapunov"'], True)])
def test_the_frames_sent_follow_the_control_stage(scenario: str, sets: list[str],
                                                  estimates: bool) -> None:
    """One rule for wcrt --scenario, describe and dbc: ControllerEstimates is sent when the
    motor kind's control stage publishes estimates."""
    from drive_hil.dbcout import frame_periods
    from drive_hil.scenario import load_scenario

    sc = load_scenario(scenario, sets)
    assert ("ControllerEstimates" in frame_periods(sc, sent_only=True)) is estimates
    assert "ControllerEstimates" in frame_periods(sc)  # the DBC carries its cycle anyway
