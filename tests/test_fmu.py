"""FMU plants (FMI 2.0 co-simulation through fmpy, the [fmu] extra): drive-hil's PMSM as a
reference FMU, built here with the C compiler, validated by fmpy, equal to the native plant,
running seed 001's experiment in lockstep and in real time; a wrong mapping, a missing
variable and a model-exchange-only FMU refused in one line; without fmpy, one line too."""

from __future__ import annotations

import json
import random
import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from drive_hil import api

fmpy = pytest.importorskip("fmpy", reason="the [fmu] extra (fmpy) is not installed")
if shutil.which("cc") is None and shutil.which("gcc") is None:
    pytest.skip("no C compiler to build the reference FMU", allow_module_level=True)

from drive_hil.emulator.fmu import build  # noqa: E402
from drive_hil.host import netns  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def fmu(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return build.build(tmp_path_factory.mktemp("fmu") / "pmsm.fmu")


def cli(*args: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "drive_hil.cli", *args], capture_output=True,
                          text=True, timeout=timeout, cwd=ROOT)


def test_the_reference_fmu_validates(fmu: Path) -> None:
    from fmpy.validation import validate_fmu

    assert validate_fmu(str(fmu)) == []
    md = fmpy.read_model_description(str(fmu))
    assert md.fmiVersion == "2.0" and md.coSimulation is not None
    names = {v.name: v for v in md.modelVariables}
    assert names["u_a"].causality == "input" and names["i_a"].causality == "output"
    assert names["r_s"].start == "1.07" or float(names["r_s"].start) == 1.07


@pytest.fixture(scope="module")
def fmu3(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return build.build(tmp_path_factory.mktemp("fmu3") / "pmsm3.fmu", fmi="3.0")


def test_the_reference_fmu_builds_for_fmi_3_and_agrees_with_fmi_2(fmu: Path, fmu3: Path,
                                                                   tmp_path: Path) -> None:
    """The same model behind the FMI 3.0 API: fmpy validates it, and seed 001 on it is the
    FMI 2.0 run to the last bit."""
    from fmpy.validation import validate_fmu

    assert validate_fmu(str(fmu3)) == []
    assert fmpy.read_model_description(str(fmu3)).fmiVersion == "3.0"
    for name, path in (("2", fmu), ("3", fmu3)):
        rep = api.run_in_process("pmsm_seed_fmu", out=tmp_path / name,
                                 overrides=[f'motor.fmu.path="{path}"'])
        assert rep.passed, rep.problems
    a, b = np.load(tmp_path / "2" / "trace.npz"), np.load(tmp_path / "3" / "trace.npz")
    for column in a.files:
        assert np.array_equal(a[column], b[column]), column


def test_the_reference_fmu_is_the_native_plant_to_the_last_bit(fmu: Path) -> None:
    """5000 periods of random phase voltages and a load: the FMU's state after each doStep
    equals the native plant's stepper's, bit for bit."""
    from fmpy.fmi2 import FMU2Slave

    from drive_hil.emulator.plant import pmsm
    from drive_hil.models.pmsm import PmsmParams
    from drive_hil.models.transforms import clarke

    md = fmpy.read_model_description(str(fmu))
    unzipped = fmpy.extract(str(fmu))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    f = FMU2Slave(guid=md.guid, unzipDirectory=unzipped,
                  modelIdentifier=md.coSimulation.modelIdentifier, instanceName="t")
    try:
        f.instantiate()
        f.setupExperiment(startTime=0.0)
        f.enterInitializationMode()
        f.setReal([vr["omega_m0"]], [20.0])
        f.exitInitializationMode()
        step = pmsm.make_stepper(PmsmParams(), 1e-4, 2)
        x: tuple[float, ...] = (0.0, 0.0, 20.0, 0.0)
        rng = random.Random(5)
        for k in range(5000):
            u = [rng.uniform(-60, 60) for _ in range(3)]
            x = step(x, (*clarke(*u), 0.7))  # type: ignore[arg-type]
            f.setReal([vr["u_a"], vr["u_b"], vr["u_c"], vr["t_load"]], [*u, 0.7])
            f.doStep(currentCommunicationPoint=k * 1e-4, communicationStepSize=1e-4)
            assert tuple(f.getReal([vr["i_d"], vr["i_q"], vr["omega_m"], vr["theta_m"]])) == x
    finally:
        f.terminate()
        f.freeInstance()
        shutil.rmtree(unzipped, ignore_errors=True)


def test_the_reference_fmus_open_bridge_is_the_native_one_to_the_last_bit(fmu: Path) -> None:
    """output_enable 0: every switch off. From currents that commutate into the diodes, at
    300 V and at 60 V (rectifying), the FMU follows drive_hil.emulator.plant.pmsm_open."""
    from fmpy.fmi2 import FMU2Slave

    from drive_hil.emulator.plant import pmsm_open
    from drive_hil.models.pmsm import PmsmParams

    md = fmpy.read_model_description(str(fmu))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    for v_dc in (300.0, 60.0):
        unzipped = fmpy.extract(str(fmu))
        f = FMU2Slave(guid=md.guid, unzipDirectory=unzipped,
                      modelIdentifier=md.coSimulation.modelIdentifier, instanceName="o")
        try:
            f.instantiate()
            f.setupExperiment(startTime=0.0)
            f.enterInitializationMode()
            f.setReal([vr["omega_m0"], vr["v_dc"]], [62.8, v_dc])
            f.exitInitializationMode()
            x: tuple[float, ...] = (0.0, 0.0, 62.8, 0.0)
            drive = pmsm_open.make_open_stepper(PmsmParams(), v_dc, 1e-4, 2)
            from drive_hil.emulator.plant import pmsm

            on = pmsm.make_stepper(PmsmParams(), 1e-4, 2)
            for k in range(400):
                enable = 1.0 if k < 100 else 0.0  # driven, then every switch off
                f.setReal([vr["u_a"], vr["u_b"], vr["u_c"], vr["t_load"],
                           vr["output_enable"]], [30.0, -15.0, -15.0, 0.0, enable])
                f.doStep(currentCommunicationPoint=k * 1e-4, communicationStepSize=1e-4)
                x = on(x, (30.0, 0.0, 0.0)) if enable else drive(x, 0.0)  # type: ignore[arg-type]
                got = tuple(f.getReal([vr["i_d"], vr["i_q"], vr["omega_m"], vr["theta_m"]]))
                assert got == x, (v_dc, k)
        finally:
            f.terminate()
            f.freeInstance()
            shutil.rmtree(unzipped, ignore_errors=True)


#: pmsm_seed's overrides that make it pmsm_seed_fmu's experiment at 1 kHz on the native plant
SEED_AT_1KHZ = ["run.control_period_s=1e-3", "run.watchdog_periods=4", "plant.substeps=8",
                'controller.discretization="sampled"', "controller.estimate.k_tp=2e-7",
                "controller.estimate.k_ti=2e-5"]
#: the MRAS gains pmsm_seed leaves to the law's defaults (MrasGains), written out
SEED_MRAS = ["controller.estimate.k_tp=1e-6", "controller.estimate.k_ti=3e-4"]
#: and pmsm_seed_fmu's that make it the paper's 0.1 ms experiment (pmsm_seed) on the FMU
FMU_AT_10KHZ = ["run.control_period_s=1e-4", "run.watchdog_periods=20", "plant.substeps=2",
                'controller.discretization="continuous"', *SEED_MRAS]


def test_the_overrides_make_the_two_scenarios_one_experiment() -> None:
    """Everything but the plant's kind is equal, so the comparisons below compare plants."""
    from drive_hil.scenario import load_scenario

    for fmu_sets, native_sets in (([], SEED_AT_1KHZ), (FMU_AT_10KHZ, SEED_MRAS)):
        a = load_scenario("pmsm_seed_fmu", fmu_sets)
        b = load_scenario("pmsm_seed", native_sets)
        for part in ("run", "plant", "load", "reference", "controller", "criteria"):
            assert getattr(a, part) == getattr(b, part), part


@pytest.mark.parametrize(("fmu_sets", "native_sets"), [([], SEED_AT_1KHZ),
                                                       (FMU_AT_10KHZ, SEED_MRAS)],
                         ids=["1kHz", "the paper's 10kHz"])
def test_seed_001_on_the_fmu_is_the_native_run(tmp_path: Path, fmu_sets: list[str],
                                               native_sets: list[str]) -> None:
    """pmsm_seed_fmu against the native plant: every trace column within 1e-9 (relative,
    1e-12 absolute near zero), the estimates within 2 %: at 1 kHz (the scenario) and at the
    paper's 0.1 ms (pmsm_seed itself)."""
    fmu_rep = api.run_in_process("pmsm_seed_fmu", out=tmp_path / "fmu", overrides=fmu_sets)
    native = api.run_in_process("pmsm_seed", out=tmp_path / "native", overrides=native_sets)
    assert fmu_rep.passed and native.passed, fmu_rep.problems
    a, b = np.load(tmp_path / "fmu" / "trace.npz"), np.load(tmp_path / "native" / "trace.npz")
    for name in b.files:
        assert np.allclose(a[name], b[name], rtol=1e-9, atol=1e-12), name
    for name, est in fmu_rep["estimates"].items():
        assert est["rel_error"] < 0.02, (name, est)
    assert fmu_rep["emulator"]["engine"]["name"] == "python"


@pytest.mark.netns
@pytest.mark.skipif(not netns.available(), reason="no private network namespace")
@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_drive_hil_run_on_the_fmu_passes(tmp_path: Path, mode: str) -> None:
    """`drive-hil run pmsm_seed_fmu`: seed 001 at 1 kHz on the reference FMU, in lockstep and
    in real time, its estimates within 2 %."""
    from .helpers import skip_if_the_rig_overran

    r = subprocess.run([*netns.unshare_argv(), sys.executable, "-m", "drive_hil.cli", "run",
                        "pmsm_seed_fmu", "--mode", mode, "--no-plots", "--quiet", "--out",
                        str(tmp_path)],
                       capture_output=True, text=True, timeout=300, cwd=ROOT)
    rep = json.loads((tmp_path / "report.json").read_text())
    skip_if_the_rig_overran(rep)
    assert rep["passed"], (rep["problems"], r.stderr)
    assert rep["mode"] == mode and rep["datasheet"]["motor"]["kind"] == "fmu"
    assert rep["control_period_s"] == 1e-3
    assert {name for name in rep["estimates"]} == {"R_s", "psi_m", "T_L"}
    for name, est in rep["estimates"].items():
        assert est["rel_error"] < 0.02, (name, est)


def _rewrite(fmu: Path, out: Path, pattern: str, new: str) -> Path:
    with zipfile.ZipFile(fmu) as src, zipfile.ZipFile(out, "w") as dst:
        for item in src.infolist():
            data = src.read(item.filename)
            if item.filename == "modelDescription.xml":
                data = re.sub(pattern, new, data.decode(), flags=re.S).encode()
            dst.writestr(item, data)
    return out


@pytest.mark.parametrize(("sets", "says"), [
    (['motor.fmu.outputs.i_a="i_x"'], "motor.fmu.outputs.i_a: the FMU has no variable 'i_x'"),
    (['motor.fmu.inputs.u_a="i_a"'], "motor.fmu.inputs.u_a: 'i_a' is a output Real, not a "
                                     "input Real"),
    (['motor.fmu.outputs.theta_m="omega_m"'], "'omega_m' is in rad/s, not rad"),
    (['motor.fmu.inputs.output_enable=""'], 'plant.safe_state "open" needs the bridge'),
])
def test_a_wrong_mapping_is_one_line_and_exit_2(fmu: Path, sets: list[str], says: str) -> None:
    r = cli("run", "pmsm_seed_fmu", "--set", f'motor.fmu.path="{fmu}"',
            *(a for s in sets for a in ("--set", s)), "--out", str(fmu.parent / "bad"))
    assert r.returncode == 2 and says in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_a_model_exchange_only_fmu_is_refused(fmu: Path) -> None:
    me = _rewrite(fmu, fmu.parent / "me.fmu", r"<CoSimulation .*?</CoSimulation>",
                  f'<ModelExchange modelIdentifier="{build.MODEL}"/>')
    r = cli("run", "pmsm_seed_fmu", "--set", f'motor.fmu.path="{me}"')
    assert r.returncode == 2 and "no co-simulation interface" in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_without_fmpy_the_kind_says_which_extra(tmp_path: Path) -> None:
    """fmpy hidden from the interpreter: `kind = "fmu"` is one line naming the extra."""
    (tmp_path / "sitecustomize.py").write_text(
        "import sys\nclass _NoFmpy:\n    def find_spec(self, name, path, target=None):\n"
        "        if name == 'fmpy' or name.startswith('fmpy.'):\n"
        "            raise ImportError('fmpy hidden')\n"
        "sys.meta_path.insert(0, _NoFmpy())\n")
    import os

    env = {**os.environ, "PYTHONPATH": f"{tmp_path}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    r = subprocess.run([sys.executable, "-m", "drive_hil.cli", "run", "pmsm_seed_fmu",
                        "--out", str(tmp_path / "run")], capture_output=True, text=True,
                       timeout=120, cwd=ROOT, env=env)
    assert r.returncode == 2, r.stderr
    assert r.stderr.strip() == ("drive-hil: error: motor.kind fmu needs fmpy: pip install "
                                "'drive-hil[fmu]'")


@pytest.mark.netns
@pytest.mark.skipif(not netns.available(), reason="no private network namespace")
def test_a_controller_written_from_the_docs_passes_on_the_fmu(tmp_path: Path) -> None:
    """examples/python_controller (the DBC and `describe --json` only) against `drive-hil
    emulator` alone on the reference FMU: the controller cannot tell the plant apart."""
    from .helpers import run_example_controller

    r, rep = run_example_controller(tmp_path, "pmsm_known", [
        "--set", 'motor.kind="fmu"', "--set", 'plant.safe_state="short"'])
    assert "ctrl=0 emu=0" in r.stdout, r.stdout + r.stderr
    assert rep["passed"] is True and rep["datasheet"]["motor"]["kind"] == "fmu"


@pytest.mark.netns
@pytest.mark.skipif(not netns.available(), reason="no private network namespace")
@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_the_docs_controller_runs_the_seed_experiment_on_the_fmu(tmp_path: Path,
                                                                 mode: str) -> None:
    """examples/python_controller on pmsm_seed_fmu at 1 kHz: it sizes its loops from the
    period it learns, so it tracks seed 001's experiment on the FMU in both modes. It
    estimates nothing, so the estimate criterion is lifted. In real time it runs at
    SCHED_FIFO 5 below the rig's 10, as a controller on a shared host must: at the normal
    scheduler beside two CPU burners it stalls for periods, and the verdict is then rightly
    the controller's (docs/fmu.md)."""
    from drive_hil.doctor import fifo_permitted

    from .helpers import run_example_controller, skip_if_the_rig_overran

    prefix: tuple[str, ...] = ()
    if mode == "realtime":
        permitted, why = fifo_permitted(5)
        if not permitted or shutil.which("chrt") is None:
            pytest.skip(f"a real-time controller needs SCHED_FIFO and chrt: {why or 'no chrt'}")
        prefix = ("chrt", "-f", "5")
    r, rep = run_example_controller(tmp_path, "pmsm_seed_fmu", [
        "--set", f'run.mode="{mode}"', "--set", "criteria.estimate_rel_error=inf"],
        controller_prefix=prefix)
    skip_if_the_rig_overran(rep)
    assert "ctrl=0 emu=0" in r.stdout, r.stdout + r.stderr
    assert rep["passed"] is True, (rep["criteria"], rep["problems"])
    assert rep["datasheet"]["motor"]["kind"] == "fmu"
    assert rep["datasheet"]["timing"]["mode"] == mode
    criteria = {c["name"]: c for c in rep["criteria"]}
    assert criteria["speed_final_error_rpm"]["passed"] is True
    assert criteria["speed_final_error_rpm"]["value"] < 1.0


def test_doctor_measures_the_fmu_plants_floor() -> None:
    """`drive-hil doctor --fmu`: a Python deadline loop stepping the FMU each tick, per rate
    (its verdict is the host's: only its presence and its counts are checked)."""
    r = cli("doctor", "--json", "--seconds", "0.05", "--rates", "500,1000", "--bus",
            "virtual:doctor", "--fmu", "builtin:pmsm")
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)
    rows = [f for f in res["floors"] if f["kind"] == "fmu"]
    assert [f["rate_hz"] for f in rows] == [500, 1000]
    assert [f["ticks"] for f in rows] == [25, 50]
    assert set(res["fmu_rates_held_hz"]) <= {500, 1000}


def test_an_fmu_whose_binary_does_not_load_is_one_line(fmu: Path) -> None:
    bad = fmu.parent / "garbage.fmu"
    with zipfile.ZipFile(fmu) as src, zipfile.ZipFile(bad, "w") as dst:
        for item in src.infolist():
            data = src.read(item.filename)
            dst.writestr(item, b"not a shared object" if item.filename.endswith(".so")
                         else data)
    r = cli("run", "pmsm_seed_fmu", "--set", f'motor.fmu.path="{bad}"',
            "--out", str(fmu.parent / "garbage"))
    assert r.returncode == 2 and "the FMU did not start" in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_an_fmu_that_fails_mid_run_is_the_rigs_failure_with_its_records(
        tmp_path: Path) -> None:
    """The FMU's doStep returns an error from 20 ms on: the run ends there as the rig's
    (exit 3, never the controller's), with the outputs off and the trace up to then."""
    failing = build.build(tmp_path / "failing.fmu", defines=("DRIVE_HIL_FMU_FAIL_AT=0.02",))
    rep = api.run_in_process("pmsm_seed_fmu", out=tmp_path / "run",
                             overrides=[f'motor.fmu.path="{failing}"'])
    assert rep["ended_by"] == "plant_error" and rep["exit_status"] == 3, rep.problems
    assert rep["failed_side"] == "rig"
    (line,) = [p for p in rep.problems if "plant failed" in p]
    assert re.match(r"rig: the plant failed: the FMU's doStep at 0\.02\d* s failed", line), line
    assert not any(p.startswith("controller:") for p in rep.problems), rep.problems
    trace = np.load(tmp_path / "run" / "trace.npz")
    assert abs(trace["t"][-1] - 0.02) <= 1e-4 + 1e-12  # the rows up to the failure


def test_builtin_fmu_where_the_cache_cannot_be_written_is_one_line() -> None:
    import os

    r = subprocess.run([sys.executable, "-m", "drive_hil.cli", "describe", "pmsm_seed_fmu"],
                       capture_output=True, text=True, timeout=120, cwd=ROOT,
                       env={**os.environ, "HOME": "/proc"})  # /proc takes no directory
    assert r.returncode == 2 and "cannot write the reference FMU" in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
