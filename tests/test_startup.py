"""Start-up: either node may come up first, with any gap; a node that gives up says why in
one line; a node process holds only its own code."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from drive_hil.host import netns

ROOT = Path(__file__).resolve().parent.parent
pytestmark = [pytest.mark.netns,
              pytest.mark.skipif(not netns.available(), reason="no private network namespace")]


def inside(case: str, out: Path, *args: str) -> dict:  # type: ignore[type-arg]
    r = subprocess.run([*netns.unshare_argv(), sys.executable, "-m", "tests.netns_runs", case,
                        str(out), *args], capture_output=True, text=True, timeout=400,
                       cwd=ROOT)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return json.loads(r.stdout.strip().splitlines()[-1])  # type: ignore[no-any-return]


@pytest.mark.parametrize("first", ["controller", "emulator"])
def test_either_node_may_start_first_five_seconds_apart(tmp_path: Path, first: str) -> None:
    res = inside("startup_order", tmp_path, first, "5")
    assert res["exit"] == {"controller": 0, "emulator": 0}, res
    rep = json.loads((tmp_path / "emulator" / "report.json").read_text())
    assert rep["passed"] is True and rep["cycles"] == 2000


def test_a_controller_that_hears_no_emulator_says_so_in_one_line(tmp_path: Path) -> None:
    r = subprocess.run([*netns.unshare_argv(), sys.executable, "-m", "drive_hil.cli",
                        "controller", "pmsm_seed", "--bus", "udp_multicast:239.74.163.2",
                        "--out", str(tmp_path), "--set", "run.startup_timeout_s=0.5"],
                       capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 1
    (line,) = r.stderr.strip().splitlines()
    assert line.startswith("drive-hil controller: stopped: no emulator heard within 0.5 s")
    assert json.loads((tmp_path / "controller.json").read_text())["exit_reason"] == "no_emulator"


def test_node_processes_hold_neither_the_other_node_nor_the_orchestrations_libraries(
        tmp_path: Path) -> None:
    r = subprocess.run([sys.executable, "-m", "drive_hil.cli", "run", "pmsm_seed", "--out",
                        str(tmp_path), "--no-plots", "--quiet", "--set", "run.duration_s=0.05"],
                       capture_output=True, text=True, timeout=300, cwd=ROOT)
    rep = json.loads((tmp_path / "report.json").read_text())
    assert rep["cycles"] == 500, r.stdout + r.stderr
    assert rep["emulator"]["foreign_modules"] == []  # no controller code, asammdf, dask, ...
    assert rep["controller"]["foreign_modules"] == []  # no emulator code, asammdf, dask, ...
