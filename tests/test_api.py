"""The Python API (drive_hil.api) and the pytest plugin's fixtures (issue 14)."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from drive_hil.api import Report, load, run_in_process, run_processes
from drive_hil.errors import ConfigError, HilError
from drive_hil.host import netns
from drive_hil.pytest_plugin import BASE_PORT, PORTS_PER_WORKER, isolate

from .helpers import against_a_foreign_controller

SHORT = ["run.duration_s=0.3"]


def test_a_ten_line_script_runs_in_a_folder_that_shadows_the_nodes(tmp_path: Path) -> None:
    for name in ("controller", "emulator", "hil"):
        (tmp_path / f"{name}.py").write_text('raise SystemExit("shadowed by a user file")\n')
    (tmp_path / "check_drive.py").write_text(textwrap.dedent("""\
        import json
        from drive_hil.api import load, run_in_process

        sc = load("pmsm_known", overrides=["run.duration_s=0.3"])
        report = run_in_process(sc, out="run")
        print(json.dumps({"passed": report.passed, "cycles": report.cycles,
                          "criteria": [c.name for c in report.criteria],
                          "final": report.criterion("speed_final_error_rpm").value}))
        """))
    r = subprocess.run([sys.executable, "check_drive.py"], cwd=tmp_path, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["passed"] is True and out["cycles"] == 3000
    assert "speed_final_error_rpm" in out["criteria"] and out["final"] < 1.0
    rep = Report.load(tmp_path / "run" / "report.json")
    assert rep.passed and rep.cycles == 3000 and (tmp_path / "run" / "trace.npz").exists()


def test_the_report_object_is_typed_and_strict_json() -> None:
    rep = run_in_process("pmsm_seed", overrides=SHORT)
    assert rep.passed, rep.failed_criteria
    assert rep.scenario == "pmsm_seed" and rep["mode"] == "lockstep"
    names = [c.name for c in rep.criteria]
    assert "missing_cycles" in names and "estimate_psi_m_rel_error" in names
    c = rep.criterion("missing_cycles")
    assert c.value == 0.0 and c.passed
    with pytest.raises(KeyError, match="no criterion 'nope'"):
        rep.criterion("nope")
    text = rep.to_json()
    assert "NaN" not in text and "Infinity" not in text
    assert Report.from_json(text) == rep
    assert rep["provenance"]["overrides"] == SHORT
    from drive_hil.report import VERDICT_KEYS

    assert tuple(rep.data)[:len(VERDICT_KEYS)] == VERDICT_KEYS  # the verdict first
    assert rep["exit_status"] == 0 and rep["ended_by"] == "finished"


def test_a_failing_run_is_a_report_not_an_exception() -> None:
    rep = run_in_process("pmsm_seed", overrides=["run.duration_s=0.05"])
    assert not rep.passed
    assert {c.name for c in rep.failed_criteria} >= {"speed_final_error_rpm"}


def test_bad_input_through_the_api_raises_one_clear_error() -> None:
    with pytest.raises(ConfigError, match=r"run\.duration_s: must be a finite number"):
        load("pmsm_seed", ["run.duration_s=inf"])
    with pytest.raises(ConfigError, match="packaged: pmsm_known"):
        load("no_such_scenario")


def test_the_emulator_alone_on_a_callers_bus_against_a_foreign_controller() -> None:
    rep, _ = against_a_foreign_controller(load("pmsm_known", SHORT), "api-foreign")
    assert rep.passed, (rep.failed_criteria, rep.problems)
    assert rep["controller"] is None and rep["processes"]["controller"] is None


def test_the_in_process_fixture_keeps_its_files_under_tmp_path(
        drive_hil_in_process: Any, tmp_path: Path) -> None:
    rep = drive_hil_in_process("pmsm_known", sets=SHORT)
    assert rep.passed
    assert (tmp_path / "drive-hil-inproc0" / "report.json").exists()
    rep2 = drive_hil_in_process("pmsm_known", sets=["run.duration_s=0.05"])
    assert (tmp_path / "drive-hil-inproc1" / "report.json").exists()
    assert rep2.cycles == 500


@pytest.mark.parametrize("worker", [0, 1, 5, 9])
def test_xdist_workers_get_their_own_ports_and_axes(worker: int) -> None:
    bus, sets, axis = isolate("udp_multicast:239.74.163.2", [], worker)
    assert bus.endswith(f",port={BASE_PORT + PORTS_PER_WORKER * worker}") and axis == 0
    bus, sets, axis = isolate("socketcan:vcan0", ["run.duration_s=1"], worker)
    assert bus == "socketcan:vcan0" and axis == worker % 8
    assert sets == ["run.duration_s=1", *([f"run.axis={worker % 8}"] if worker else [])]
    # a test that chose its axis keeps it
    assert isolate("socketcan:vcan0", ["run.axis=2"], worker)[1:] == (["run.axis=2"], 2)


@pytest.mark.netns
@pytest.mark.skipif(not netns.available(), reason="no private network namespace")
def test_run_processes_is_drive_hil_run(tmp_path: Path) -> None:
    rep = run_processes("pmsm_known", overrides=SHORT, out=tmp_path / "run")
    assert rep.passed, (rep.failed_criteria, rep.problems)
    assert rep["processes"]["emulator"] != rep["processes"]["controller"]
    assert (tmp_path / "run" / "frames.blf").exists()
    with pytest.raises(HilError, match=r"run\.seed: must be >= 0"):
        run_processes("pmsm_known", overrides=["run.seed=-1"], out=tmp_path / "bad")


def test_ctrl_c_ends_an_in_process_run_with_its_records(tmp_path: Path) -> None:
    import signal
    import time

    script = tmp_path / "long.py"
    out_dir = tmp_path / "run"
    script.write_text(textwrap.dedent(f"""\
        from drive_hil.api import load, run_in_process
        sc = load("pmsm_seed", overrides=["run.duration_s=60"])
        print("go", flush=True)
        rep = run_in_process(sc, out={str(out_dir)!r})
        print(rep["ended_by"], rep.passed, rep.cycles)
        """))
    proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=tmp_path)
    assert proc.stdout is not None and proc.stdout.readline().strip() == "go"
    time.sleep(1.0)  # inside the run (it lasts minutes), however far it has come
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    ended_by, passed, cycles = out.split()
    assert ended_by == "interrupted" and passed == "False" and int(cycles) < 600_000
    rep = Report.load(tmp_path / "run" / "report.json")
    assert rep.problems[0] == "rig: interrupted by SIGINT"
    with np.load(tmp_path / "run" / "trace.npz") as z:
        assert z["t"].size == int(cycles)  # the trace so far, every row
