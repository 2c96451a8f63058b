"""drive-hil as an installed tool (issue 14, the parts done): packaged DBC and scenarios, names no
user file can shadow, --version, --mode, --json, provenance in the report."""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from drive_hil.host import netns

ROOT = Path(__file__).resolve().parent.parent
DRIVE_HIL = Path(sys.executable).parent / "drive-hil"
needs_netns = pytest.mark.skipif(not netns.available(), reason="no private network namespace")


def _build_wheel(tmp_path_factory: pytest.TempPathFactory, env: dict[str, str] | None = None,
                 name: str = "wheel") -> Path:
    out = tmp_path_factory.mktemp(name)
    # build from a copy: setuptools writes build/ and *.egg-info beside the sources
    src = out / "src"
    subprocess.run(["git", "clone", "-q", "--no-hardlinks", str(ROOT), str(src)], check=True,
                   timeout=120)
    for rel in subprocess.run(["git", "ls-files", "-m", "-o", "--exclude-standard"],
                              cwd=ROOT, capture_output=True, text=True).stdout.split():
        if (ROOT / rel).is_file():  # the working tree as it is, committed or not
            (src / rel).parent.mkdir(parents=True, exist_ok=True)
            (src / rel).write_bytes((ROOT / rel).read_bytes())
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps",
                        "-w", str(out), str(src)],
                       capture_output=True, text=True, timeout=300,
                       env={**os.environ, **(env or {})})
    assert r.returncode == 0, r.stderr[-2000:]
    (whl,) = out.glob("drive_hil-*.whl")
    return whl


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _build_wheel(tmp_path_factory)


@pytest.fixture(scope="module")
def wheel_without_compiler(tmp_path_factory: pytest.TempPathFactory) -> Path:
    # a machine without a C compiler: the optional extensions fail to build, quietly
    return _build_wheel(tmp_path_factory, {"CC": "/bin/false"}, "wheel-nocc")


def _fresh_venv(wheel: Path, tmp_path: Path) -> tuple[Path, Path]:
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    py = venv / "bin" / "python"
    r = subprocess.run([str(py), "-m", "pip", "install", "-q", "--no-deps", "--no-index",
                        str(wheel)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    site = subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"],
                          capture_output=True, text=True, check=True).stdout.strip()
    deps = [p for p in sys.path if p.endswith("site-packages")]
    Path(site, "deps-from-the-test-env.pth").write_text("\n".join(deps) + "\n")
    return venv, Path(site)


def test_the_wheel_carries_the_compiled_engine_and_without_a_compiler_it_does_not(
        wheel: Path, wheel_without_compiler: Path) -> None:
    names = set(zipfile.ZipFile(wheel).namelist())
    assert any(n.startswith("drive_hil/emulator/_rtengine.") and n.endswith(".so")
               for n in names), sorted(names)
    assert any(n.startswith("drive_hil/wire/_fastlink.") and n.endswith(".so") for n in names)
    plain = set(zipfile.ZipFile(wheel_without_compiler).namelist())
    assert not [n for n in plain if n.endswith(".so")]


@pytest.mark.netns
@needs_netns
def test_without_a_compiler_it_runs_on_the_python_engine(wheel_without_compiler: Path,
                                                         tmp_path: Path) -> None:
    venv, _ = _fresh_venv(wheel_without_compiler, tmp_path)
    exe = venv / "bin" / "drive-hil"
    env = {k: v for k, v in os.environ.items() if k != "DRIVE_HIL_ENGINE"}
    run = subprocess.run([str(exe), "run", "pmsm_seed", "--json", "--no-plots", "--out",
                          str(tmp_path / "run"), "--set", "run.duration_s=0.3"],
                         capture_output=True, text=True, timeout=300, cwd=tmp_path, env=env)
    assert run.returncode == 0, run.stderr[-2000:]
    rep = json.loads(run.stdout)
    assert rep["passed"] is True
    for side in ("emulator", "controller"):
        e = rep[side]["engine"]
        assert e["name"] == "python" and "not built" in e["reason"], e
    doc = subprocess.run([str(exe), "doctor", "--json", "--seconds", "0.05", "--rates", "1000"],
                         capture_output=True, text=True, timeout=300, cwd=tmp_path, env=env)
    assert doc.returncode == 0, doc.stderr[-2000:]
    res = json.loads(doc.stdout)
    assert res["engine"]["compiled_built"] is False
    assert res["engine"]["real_time_runs_on"] == "python"


def test_the_wheel_ships_the_dbc_the_scenarios_and_one_package(wheel: Path) -> None:
    names = set(zipfile.ZipFile(wheel).namelist())
    assert "drive_hil/data/dbc/drive.dbc" in names
    for s in (ROOT / "scenarios").glob("*.toml"):
        assert f"drive_hil/data/scenarios/{s.name}" in names
    assert "drive_hil/emulator/node.py" in names and "drive_hil/controller/node.py" in names
    for src in ("fmu/pmsm_core.h", "fmu/pmsm_fmu.c", "fmu/pmsm_fmu3.c", "pmsm_plant.h"):
        assert f"drive_hil/emulator/{src}" in names  # the reference FMU builds anywhere
    tops = {n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")}
    assert tops == {"drive_hil"}  # nothing a user's controller.py or emulator.py can shadow


@pytest.mark.netns
@needs_netns
def test_from_a_wheel_in_a_fresh_venv_in_a_folder_that_shadows_everything(
        wheel: Path, tmp_path: Path) -> None:
    # the dependencies (python-can, cantools, ...) from this test's environment, not drive-hil
    venv, site_dir = _fresh_venv(wheel, tmp_path)
    py = venv / "bin" / "python"
    site = str(site_dir)
    work = tmp_path / "project"
    work.mkdir()
    for name in ("controller", "emulator", "hil"):
        (work / f"{name}.py").write_text('raise SystemExit("shadowed by a user file")\n')
    exe = venv / "bin" / "drive-hil"

    def cli(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([str(exe), *args], capture_output=True, text=True, timeout=300,
                              cwd=work)

    v = cli("--version")
    assert v.returncode == 0 and v.stdout.startswith("drive-hil "), v.stderr
    run = cli("run", "pmsm_seed", "--json", "--no-plots", "--set", "run.duration_s=0.3")
    assert run.returncode == 0, run.stderr[-2000:]
    rep = json.loads(run.stdout)
    assert rep["passed"] is True and rep["cycles"] == 3000
    assert rep["scenario_file"].startswith(site)  # the scenario packaged in the wheel
    w = cli("wcrt", "--scenario", "pmsm_seed")
    assert w.returncode == 1 and "NOT schedulable" in w.stdout  # 0.1 ms on 1 Mbit/s
    (work / "check.py").write_text(
        "import drive_hil\n"
        "from drive_hil.api import load, run_in_process\n"
        "sc = load('pmsm_known', overrides=['run.duration_s=0.3'])\n"
        "report = run_in_process(sc)\n"
        "print(drive_hil.__file__)\n"
        "print(report.passed, report.cycles)\n")
    s = subprocess.run([str(py), "check.py"], capture_output=True, text=True, timeout=300,
                       cwd=work)
    assert s.returncode == 0, s.stderr[-2000:]
    where, verdict = s.stdout.strip().splitlines()
    assert where.startswith(site) and verdict == "True 3000"
    bad = cli("run", "pmsm_seed", "--set", "run.duration_s=inf")
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1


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


def test_an_unknown_scenario_name_answers_did_you_mean() -> None:
    r = subprocess.run([sys.executable, "-m", "drive_hil.cli", "run", "pmsm_sed"],
                       capture_output=True, text=True, timeout=60, cwd=ROOT)
    (line,) = r.stderr.strip().splitlines()
    assert r.returncode == 2 and line.endswith("did you mean pmsm_seed?")
    r = subprocess.run([sys.executable, "-m", "drive_hil.cli", "run", "zzz"],
                       capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 2 and "packaged: pmsm_known" in r.stderr  # nothing close: the list


@pytest.mark.netns
@needs_netns
def test_sweep_json_is_the_summary_on_stdout(tmp_path: Path) -> None:
    r = subprocess.run([str(DRIVE_HIL), "sweep", "pmsm_known", "--grid",
                        "controller.k_w2=140,100", "--set", "run.duration_s=0.2",
                        "--out", str(tmp_path / "sw"), "--json"],
                       capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert r.returncode in (0, 1), r.stderr
    summary = json.loads(r.stdout)  # stdout holds the JSON and nothing else
    assert summary["runs"] == 2 and len(summary["rows"]) == 2
    assert [row["run"] for row in summary["rows"]] == ["k_w2=140", "k_w2=100"]  # grid order
    assert [row["controller.k_w2"] for row in summary["rows"]] == [140, 100]  # TOML types
    assert summary["runs_passed"] == sum(row["passed"] for row in summary["rows"])
    csv_rows = (tmp_path / "sw" / "summary.csv").read_text().splitlines()
    assert len(csv_rows) == 3


@pytest.mark.parametrize(("grid", "message"), [
    (["run.seed=1,2", "run.seed=3"], "--grid run.seed is given twice"),
    (["run.seed=1,1"], "1 given more than once"),
])
def test_a_sweep_that_would_lose_runs_is_refused_before_any_runs(
        tmp_path: Path, grid: list[str], message: str) -> None:
    args = [a for g in grid for a in ("--grid", g)]
    r = subprocess.run([sys.executable, "-m", "drive_hil.cli", "sweep", "pmsm_known", *args,
                        "--out", str(tmp_path / "sw")],
                       capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 2 and message in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and not (tmp_path / "sw").exists()


def test_a_sweep_on_a_bad_bus_is_one_line_before_any_runs(tmp_path: Path) -> None:
    r = subprocess.run([sys.executable, "-m", "drive_hil.cli", "sweep", "pmsm_known", "--grid",
                        "run.seed=1,2", "--bus", "nope:x", "--out", str(tmp_path / "sw")],
                       capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 2 and r.stderr.startswith("drive-hil: error: "), r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and not (tmp_path / "sw").exists()


@pytest.mark.netns
@needs_netns
def test_ctrl_c_stops_a_sweep_keeps_what_ran_and_writes_the_summary(tmp_path: Path) -> None:
    """SIGINT once the first run has its report (an event): queued runs never start, the
    running one ends with its records, summary.csv has every row, exit 130."""
    import signal

    from .helpers import signal_once_it_exists

    out = tmp_path / "sw"
    proc = subprocess.Popen([str(DRIVE_HIL), "sweep", "pmsm_known", "--grid",
                             "run.seed=1,2,3,4,5,6", "--jobs", "1", "--set",
                             "run.duration_s=0.3", "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=tmp_path)
    err = signal_once_it_exists(proc, out / "seed=1" / "report.json", signal.SIGINT)
    assert proc.returncode == 130, err
    assert "sweep interrupted" in err and "Traceback" not in err
    import csv

    with (out / "summary.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [r["run"] for r in rows] == [f"seed={i}" for i in range(1, 7)]
    assert rows[0]["exit_status"] in ("0", "1")  # it ran
    assert rows[-1]["problem"] == "not run: the sweep was interrupted"
    assert not (out / "seed=6").exists()  # a queued run never started


def test_a_stop_signal_after_the_forwarded_run_ended_keeps_its_status() -> None:
    """The sweep's SIGINT can cross a run's end: the run outside the namespace has its
    status by then and must exit with it, not die by the signal (CI saw exit -2)."""
    script = ("import os, signal, sys\n"
              "from drive_hil.runner import _run_forwarding\n"
              "code = _run_forwarding([sys.executable, '-c', 'raise SystemExit(1)'], "
              "dict(os.environ))\n"
              "os.kill(os.getpid(), signal.SIGINT)\n"
              "os.kill(os.getpid(), signal.SIGTERM)\n"
              "sys.exit(code)\n")
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 1 and "Traceback" not in r.stderr, (r.returncode, r.stderr)


@pytest.mark.netns
@needs_netns
def test_a_failed_sweep_row_says_why(tmp_path: Path) -> None:
    r = subprocess.run([str(DRIVE_HIL), "sweep", "pmsm_known", "--grid", "run.seed=1",
                        "--set", "run.duration_s=0.05", "--set",
                        "criteria.speed_final_error_rpm=1e-9", "--out", str(tmp_path / "sw"),
                        "--json", "--junit", str(tmp_path / "sweep.xml")],
                       capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert r.returncode == 1, r.stderr
    (row,) = json.loads(r.stdout)["rows"]
    assert row["passed"] is False
    assert "speed_final_error_rpm" in row["failed_criteria"]
    assert row["problem"].startswith("criteria failed: ") and "speed_final_error_rpm" in row[
        "problem"]
    # and in JUnit XML: one suite, the run's case failed with the same reason
    import xml.etree.ElementTree as ET

    (suite,) = ET.parse(tmp_path / "sweep.xml").getroot().findall("testsuite")
    (case,) = suite.findall("testcase")
    assert case.get("name") == row["run"]
    assert case.find("failure").get("message") == row["problem"]


@pytest.mark.netns
@needs_netns
def test_sweep_shows_a_progress_bar_on_a_terminal(tmp_path: Path) -> None:
    import fcntl
    import struct
    import termios

    master, slave = os.openpty()
    # a terminal 120 columns wide (a fresh pty is 0 x 0, where tqdm draws nothing)
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 120, 0, 0))
    try:
        proc = subprocess.run([str(DRIVE_HIL), "sweep", "pmsm_known", "--grid",
                               "run.seed=1,2", "--set", "run.duration_s=0.05",
                               "--out", str(tmp_path / "sw")],
                              stdout=subprocess.PIPE, stderr=slave, text=True, timeout=600)
        os.close(slave)
        seen = b""
        with contextlib.suppress(OSError):  # EIO once the pty has no writer left
            while chunk := os.read(master, 65536):
                seen += chunk
    finally:
        os.close(master)
    assert proc.returncode in (0, 1)
    text = seen.decode(errors="replace")
    assert "sweep" in text and "2/2" in text and "passed=" in text, text[-500:]
