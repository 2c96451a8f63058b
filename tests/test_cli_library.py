"""drive-hil as an installed tool (issue 14, the parts done): packaged DBC and scenarios, names no
user file can shadow, --version, --mode, --json, provenance in the report."""

from __future__ import annotations

import json
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from drive_hil.host import netns

ROOT = Path(__file__).resolve().parent.parent
DRIVE_HIL = Path(sys.executable).parent / "drive-hil"
needs_netns = pytest.mark.skipif(not netns.available(), reason="no private network namespace")


def test_the_wheel_ships_the_dbc_and_the_scenarios(tmp_path: Path) -> None:
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps",
                        "-w", str(tmp_path), str(ROOT)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    (wheel,) = tmp_path.glob("drive_hil-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    assert "drive_hil/data/dbc/drive.dbc" in names
    for s in (ROOT / "scenarios").glob("*.toml"):
        assert f"drive_hil/data/scenarios/{s.name}" in names


@pytest.mark.netns
@needs_netns
def test_it_runs_by_scenario_name_from_a_folder_that_shadows_its_packages(
        tmp_path: Path) -> None:
    for name in ("controller", "emulator", "hil", "drive_hil"):
        (tmp_path / f"{name}.py").write_text('raise SystemExit("shadowed by a user file")\n')

    def run(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([str(DRIVE_HIL), *args], capture_output=True, text=True,
                              timeout=300, cwd=tmp_path)

    v = run("--version")
    assert v.returncode == 0 and v.stdout.startswith("drive-hil ")
    listed = run("scenarios")
    assert listed.returncode == 0 and "pmsm_seed" in listed.stdout
    r = run("run", "pmsm_seed", "--json", "--no-plots", "--mode", "lockstep",
            "--set", "run.duration_s=0.05")
    assert "shadowed" not in r.stdout + r.stderr
    assert r.returncode in (0, 1), r.stderr
    rep = json.loads(r.stdout)  # the report on stdout, nothing else
    assert rep["mode"] == "lockstep" and rep["cycles"] == 500
    prov = rep["provenance"]
    assert prov["drive_hil_version"] == v.stdout.split()[1]
    assert len(prov["dbc_sha256"]) == 64 and len(prov["scenario_sha256"]) == 64
    assert prov["overrides"] == ["run.duration_s=0.05", 'run.mode="lockstep"']
    assert prov["motor"]["kind"] == "pmsm" and prov["motor"]["r_s"] == 1.07
    assert (tmp_path / "runs" / "latest" / "report.json").exists()


def test_a_scenario_that_is_not_utf8_is_one_line_and_exit_2(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_bytes(b"name = \"\xff\xfe\"\n")
    r = subprocess.run([sys.executable, "-m", "drive_hil.cli", "run", str(bad)],
                       capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "is not UTF-8" in lines[0], r.stderr


def test_an_unknown_scenario_name_lists_the_packaged_ones() -> None:
    r = subprocess.run([sys.executable, "-m", "drive_hil.cli", "run", "pmsm_sed"],
                       capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 2 and "packaged: pmsm_known" in r.stderr
