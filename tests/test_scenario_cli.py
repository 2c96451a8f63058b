"""Scenario validation and the CLI's exit status for user mistakes (2, one line, no traceback)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from drive_hil.errors import ConfigError
from drive_hil.scenario import load_scenario, parse_override


def test_seed_scenario_loads_with_the_required_keys(scenario_path: Path) -> None:
    sc = load_scenario(scenario_path)
    assert sc.run.mode == "lockstep"
    assert sc.run.control_period_s == 1e-4
    assert sc.run.duration_s >= 0.3
    assert sc.motor.kind == "pmsm"
    assert sc.reference.speed_rpm == 600 and sc.reference.i_d_a == 1.0
    assert sc.load.kind == "step" and sc.load.torque_nm == 1.0 and sc.load.start_s == 0.1
    assert sc.cycles == round(sc.run.duration_s / 1e-4)


def test_an_unstable_srm_speed_loop_is_refused() -> None:
    # the SRM kind's own check (drive_hil.motors.srm): K_e0 < K_a K_w
    with pytest.raises(ConfigError, match="makes the SRM speed loop unstable"):
        load_scenario("scenarios/srm_trapezoid.toml", ["controller.k_e0=2e5"])


def test_a_key_of_another_motor_kind_is_an_unknown_key() -> None:
    """[controller] and [criteria] take the shared keys and the motor kind's own: the SRM's
    law on a PMSM (or the PMSM's gains on an SRM) is refused, naming what the kind takes."""
    with pytest.raises(ConfigError, match=r"unknown key k_e0 in \[controller\].*k_w1"):
        load_scenario("scenarios/pmsm_seed.toml", ["controller.k_e0=2e5"])
    with pytest.raises(ConfigError, match=r"unknown key k_w1 in \[controller\].*update_law"):
        load_scenario("scenarios/srm_trapezoid.toml", ["controller.k_w1=1"])
    with pytest.raises(ConfigError, match=r"unknown key load in \[controller.estimate\]"):
        load_scenario("scenarios/srm_trapezoid.toml", ["controller.estimate.load=true"])
    with pytest.raises(ConfigError, match=r"unknown key torque_ripple in \[criteria\]"):
        load_scenario("scenarios/pmsm_seed.toml", ["criteria.torque_ripple=0.1"])
    srm = load_scenario("scenarios/srm_trapezoid.toml",
                        ["criteria.torque_ripple=0.4", "controller.estimate.publish_period_s=2e-3"])
    assert srm.criteria.settings.torque_ripple == 0.4  # the kind's own criterion
    assert srm.controller.estimate.publish_period_s == 2e-3  # shared by every kind


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("run.nope=1", "unknown key nope in [run]"),
        ("nope.x=1", "unknown key nope in top level"),
        ("run.mode=fast", "run.mode: 'fast' is not one of"),
        ("run.control_period_s=0", "must be > 0"),
        ("run.duration_s=\"long\"", "expected a number"),
        ("motor.pmsm.l_d=-1", "l_d must be a positive number"),
        ("run.watchdog_periods=3000", "must be <= 2000"),
        ("run.log_file=\"x.zip\"", "unsupported log format"),
        ("run.duration_s=nan", "NaN"),
        ("controller.k_w1=-1", "controller.k_w1: must be >= 0"),
    ],
)
def test_bad_values_name_the_key(scenario_path: Path, override: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message.replace("[", r"\[").replace("]", r"\]")):
        load_scenario(scenario_path, [override])


def test_a_bad_value_of_the_kinds_own_key_names_it() -> None:
    with pytest.raises(ConfigError, match=r"controller\.adapt_gain: must be >= 0"):
        load_scenario("scenarios/srm_trapezoid.toml", ["controller.adapt_gain=-1"])


def test_override_values_are_toml_with_bare_string_fallback() -> None:
    assert parse_override("a.b=0.5") == (["a", "b"], 0.5)
    assert parse_override("a=true") == (["a"], True)
    assert parse_override('a="x"') == (["a"], "x")
    assert parse_override("a=step") == (["a"], "step")
    with pytest.raises(ConfigError):
        parse_override("novalue")


def test_bad_toml_and_missing_file(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[run\nmode = ")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_scenario(bad)
    with pytest.raises(ConfigError, match=r"no scenario file .*missing\.toml"):
        load_scenario(tmp_path / "missing.toml")


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "drive_hil.cli", *args], capture_output=True,
                          text=True, timeout=60)


@pytest.mark.parametrize(
    "args",
    [
        ["run", "scenarios/missing.toml"],
        ["run", "scenarios/pmsm_seed.toml", "--set", "run.bogus=1"],
        ["run", "scenarios/pmsm_seed.toml", "--bus", "nonsense"],
        ["run", "scenarios/pmsm_seed.toml", "--bus", "nosuchiface:x"],
        ["run", "scenarios/pmsm_seed.toml", "--bus", "virtual:x"],
        ["emulator", "scenarios/pmsm_seed.toml", "--bus", "socketcan:nosuchcan0"],
        # issue 14's list: each was a traceback or silently accepted
        ["run", "pmsm_seed", "--set", "run.duration_s=inf"],
        ["run", "pmsm_seed", "--set", "run.command_timeout_s=inf"],
        ["run", "pmsm_seed", "--set", "run.startup_timeout_s=inf"],
        ["run", "pmsm_seed", "--set", "run.peer_timeout_s=inf"],
        ["run", "pmsm_seed", "--set", "run.peer_timeout_s=1e300"],
        ["run", "pmsm_seed", "--set", "run.seed=-1", "--set", 'load.kind="random"'],
        ["run", "pmsm_seed", "--set", "plant.v_dc=inf"],
        ["run", "pmsm_seed", "--set", "motor.pmsm.r_s=inf"],
        ["run", "pmsm_seed", "--bus", "udp_multicast:239.74.163.2,bogus=1"],
        ["run", "pmsm_seed", "--bus", "udp_multicast:239.74.163.2,link=python-can,bogus=1"],
        ["emulator", "pmsm_seed", "--bus", "socketcan:vcan9,bogus=1"],
        # a bus that cannot be opened: the node's reason, once, from run itself
        ["run", "pmsm_seed", "--bus", "socketcan:nosuchcan0"],
        ["run", "pmsm_seed", "--bus", "udp_multicast:239.74.163.2,port=70000"],
    ],
)
def test_cli_user_errors_exit_2_with_one_line(args: list[str]) -> None:
    r = _cli(*args)
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("drive-hil: error:"), r.stderr


@pytest.mark.parametrize("args", [
    ["run", "pmsm_seed", "--wall-timeout", "-1"],
    ["run", "pmsm_seed", "--wall-timeout", "nan"],
    ["run", "pmsm_seed", "--wall-timeout", "inf"],
    ["wcrt", "--bitrate", "0"],
    ["analyze", "x.blf", "--bitrate", "-5"],
    ["sweep", "pmsm_seed", "--jobs", "0", "--out", "x"],
    ["nonsense"],
])
def test_usage_errors_are_one_line_too(args: list[str]) -> None:
    r = _cli(*args)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and ": error: " in lines[0], r.stderr


@pytest.mark.parametrize("sub", ["run", "emulator", "controller"])
@pytest.mark.parametrize("where", ["a file", "under a file"])
def test_a_bad_out_folder_is_one_line_and_exit_2(tmp_path: Path, sub: str, where: str) -> None:
    afile = tmp_path / "afile"
    afile.write_text("x")
    out = afile if where == "a file" else afile / "sub"
    r = _cli(sub, "pmsm_seed", "--out", str(out), "--set", "run.duration_s=0.01")
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and f"--out {out}" in lines[0], r.stderr


def test_a_log_file_in_a_missing_folder_is_made_before_the_run(tmp_path: Path) -> None:
    from drive_hil.runner import prepare_out

    sc = load_scenario("pmsm_seed", ['run.log_file="logs/today/frames.blf"'])
    prepare_out(tmp_path / "out", sc)
    assert (tmp_path / "out" / "logs" / "today").is_dir()


@pytest.mark.parametrize("sub", ["run", "emulator", "controller"])
def test_every_subcommand_has_help(sub: str) -> None:
    r = _cli(sub, "--help")
    assert r.returncode == 0 and "--bus" in r.stdout and "--set" in r.stdout


@pytest.mark.parametrize(("args", "hint"), [
    (["runn", "pmsm_seed"], "did you mean run?"),
    (["run", "pmsm_seed", "--set", "run.duraton_s=1"], "did you mean duration_s?"),
    (["run", "pmsm_seed", "--bus", "udp_multicast:239.74.163.2,hop_limt=1"],
     "did you mean hop_limit?"),
])
def test_a_typo_gets_did_you_mean_in_one_line(args: list[str], hint: str) -> None:
    root = Path(__file__).resolve().parent.parent
    r = subprocess.run([sys.executable, "-m", "drive_hil.cli", *args], capture_output=True,
                       text=True, timeout=60, cwd=root)
    (line,) = r.stderr.strip().splitlines()
    assert r.returncode == 2 and hint in line, line
