"""Fault injection: every wire fault in both directions is detected as often as injected;
plant faults, trips and a flood of bad frames are counted and end in a safe state."""

from __future__ import annotations

import dataclasses
import random
import time
from typing import Any

import can
import pytest

from drive_hil.errors import ConfigError
from drive_hil.faults import fault_table
from drive_hil.scenario import load_scenario

from .helpers import run_nodes

FAST = ["run.duration_s=0.12", "run.command_timeout_s=0.01", "criteria.lost_frames=100000",
        "run.watchdog_periods=50"]


def run_pair(overrides: list[str], channel: str, intruder: Any = None) -> tuple[Any, Any, Any]:
    return run_nodes("pmsm_seed", overrides, channel, intruder)


def _fault(kind: str, target: str, **extra: Any) -> list[str]:
    base = {"kind": f'"{kind}"', "target": f'"{target}"', "start_s": 0.02, "end_s": 0.1,
            **extra}
    body = ", ".join(f"{k} = {v}" for k, v in base.items())
    return [f"faults=[{{{body}}}]"]


PROTECTED = [
    ("drop", {"probability": 0.05}),
    ("duplicate", {"probability": 0.05}),
    ("reorder", {"probability": 0.03}),
    ("corrupt", {"probability": 0.05}),
    ("wrong_crc", {"probability": 0.05}),
    ("wrong_counter", {"probability": 0.05}),
    ("burst_loss", {"count": 5, "interval_s": 0.02}),
]


@pytest.mark.parametrize("target", ["EncoderSample", "PhaseCurrents", "VoltageCommand"])
@pytest.mark.parametrize(("kind", "params"), PROTECTED, ids=[k for k, _ in PROTECTED])
def test_wire_fault_matrix_detected_equals_injected(kind: str, params: dict[str, Any],
                                                    target: str) -> None:
    sc, e, c = run_pair([*FAST, *_fault(kind, target, **params)], f"fm-{kind}-{target}")
    assert e.exit_reason == "finished", e.safe_state
    table = fault_table(sc.faults, e.summary(), c.summary())
    (entry,) = table
    assert entry["injected"] > 0, "the fault must actually fire"
    assert entry["detected"] == entry["injected"], entry


def test_a_run_without_faults_detects_nothing() -> None:
    """The other half of the matrix: a clean run has none of the signatures."""
    _sc, e, c = run_pair(FAST, "fm-clean")
    for side in (e.summary()["e2e"], c.summary()["e2e"]):
        for counts in side.values():
            assert counts["WRONGCRC"] == counts["WRONGSEQUENCE"] == counts["REPEATED"] == 0
            assert counts["lost"] == 0


def test_flood_of_bad_frames_is_counted_and_the_run_goes_on() -> None:
    n_flood = 3000

    def flood(channel: str) -> None:
        bus = can.Bus(interface="virtual", channel=channel)
        rng = random.Random(5)
        try:
            time.sleep(0.02)
            for _ in range(n_flood):
                fid = rng.choice([0x100, 0x300, 0x110, 0x123, 0x7FF, 0x101])
                data = bytes(rng.randrange(256) for _ in range(rng.choice([0, 3, 8, 8])))
                bus.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))
        finally:
            bus.shutdown()

    sc, e, _c = run_pair(["run.duration_s=0.3", "criteria.lost_frames=100000"], "fm-flood", flood)
    assert e.exit_reason == "finished" and e.cycles == sc.cycles
    rx = e.rx_counters
    counted = (rx.unknown_id + rx.other_axis + rx.wrong_length + rx.wrong_crc + rx.out_of_range
               + rx.e2e_sequence + rx.stale_command + rx.future_command)
    # every flood frame the emulator saw is accounted for; a random frame almost never has
    # a valid CRC, and never makes a wrong command (the run still tracks)
    assert counted >= 0.95 * n_flood
    from drive_hil.report import tracking

    assert tracking(sc, e.trace)["speed_final_error_rpm"] < 5.0


@pytest.mark.parametrize(("override", "fault"), [("plant.max_current_a=0.5", "OVERCURRENT"),
                                                 ("plant.max_speed_rpm=300", "OVERSPEED")])
def test_protection_trips_to_the_safe_state(override: str, fault: str) -> None:
    _, e, c = run_pair([override, "run.duration_s=0.3"], f"trip-{fault}")
    assert e.safe_state["entered"] and e.safe_state["fault"] == fault
    assert e.exit_reason == "safe_state"
    assert c.exit_reason == "emulator_safe_state"  # the controller saw it on the bus


@pytest.mark.parametrize("kind,target,value", [
    ("stuck_encoder", "encoder", 0.0), ("encoder_noise", "encoder", 0.001),
    ("encoder_offset", "encoder", 0.01), ("current_sensor_gain", "currents", 1.1),
    ("current_sensor_offset", "currents", 0.2), ("open_phase", "plant", 0.0),
    ("parameter_drift", "plant", 0.5)])
def test_plant_faults_are_injected_and_change_the_run(kind: str, target: str,
                                                      value: float) -> None:
    over = ["run.duration_s=0.15", "criteria.lost_frames=100000",
            *_fault(kind, target, value=value)]
    sc, e, c = run_pair(over, f"pf-{kind}")
    (entry,) = fault_table(sc.faults, e.summary(), c.summary())
    assert entry["injected"] > 0 and entry["detected"] is None
    assert entry["target"] == target  # what it acts on, never "sensor" for the plant
    loose = dataclasses.replace(sc.faults[0], target="sensor")  # the default, taken loosely
    (loose_entry,) = fault_table((loose,), e.summary(), c.summary())
    assert loose_entry["target"] == target
    _, clean, _ = run_pair(["run.duration_s=0.15"], f"pf-clean-{kind}")
    differs = any(abs(a - b) > 1e-9 for a, b in zip(e.trace["i_d"], clean.trace["i_d"],
                                                     strict=False))
    assert differs, "a fault that changes nothing is not injected"


@pytest.mark.parametrize("bad", [
    'faults=[{kind = "drop", target = "Nonsense"}]',
    'faults=[{kind = "delay", target = "sensor"}]',
    'faults=[{kind = "drop", start_s = 0.5, end_s = 0.1}]',
    'faults=[{kind = "teleport"}]',
    'faults=[{kind = "open_phase", target = "plant", phase = "all"}]',
    'faults=[{kind = "drop", bogus = 1}]',
])
def test_bad_fault_tables_are_config_errors(bad: str) -> None:
    with pytest.raises(ConfigError):
        load_scenario("scenarios/pmsm_seed.toml", [bad])


def test_a_drift_the_motor_has_no_parameter_for_is_refused_and_its_own_changes_the_run(
        tmp_path) -> None:  # type: ignore[no-untyped-def]
    import numpy as np
    import pytest

    from drive_hil.api import run_in_process
    from drive_hil.errors import ConfigError
    from drive_hil.scenario import load_scenario

    with pytest.raises(ConfigError, match=r"'psi_m' is not a parameter of the srm motor"):
        load_scenario("srm_trapezoid", ['faults=[{kind="parameter_drift", parameter="psi_m"}]'])
    base = ["run.duration_s=0.05"]
    run_in_process("srm_trapezoid", overrides=base, out=tmp_path / "plain")
    plain = np.load(tmp_path / "plain" / "trace.npz")
    for name in ("r", "r_s"):  # the SRM's own name, and the PMSM's for the same resistance
        drift = f'faults=[{{kind="parameter_drift", parameter="{name}", value=20.0}}]'
        run_in_process("srm_trapezoid", overrides=[*base, drift], out=tmp_path / name)
        drifted = np.load(tmp_path / name / "trace.npz")
        currents = ("i_1", "i_2", "i_3")
        assert any(not np.array_equal(plain[c], drifted[c]) for c in currents), name


def test_a_run_shorter_than_two_ripple_windows_still_gives_a_report() -> None:
    from drive_hil.api import run_in_process

    rep = run_in_process("srm_trapezoid", overrides=["run.duration_s=0.02",
                                                     "criteria.torque_ripple=0.5"])
    assert rep.data["torque_ripple"] is None  # too short to judge, never an exception
    assert rep.criterion("torque_ripple").value is None and rep.cycles == 200
