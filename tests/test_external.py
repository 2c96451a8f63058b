"""For a controller that is not drive-hil's own (issue 15): the DBC with a scenario's true
cycle times, the datasheet of a scenario (describe), evidence in failure reasons."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cantools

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


def test_dbc_to_an_unwritable_place_is_one_line(tmp_path: Path) -> None:
    (tmp_path / "afile").write_text("x")
    r = _cli("dbc", "--scenario", "pmsm_seed", "-o", str(tmp_path / "afile" / "x.dbc"))
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
