"""JUnit XML of a run (drive-hil run --junit): the structure Jenkins and GitLab read."""

from __future__ import annotations

import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from drive_hil.host import netns
from drive_hil.junit import sweep_suite
from drive_hil.junit import testsuite as suite_of

ROOT = Path(__file__).resolve().parent.parent


def test_each_criterion_is_a_testcase_and_a_problem_fails_the_run_case() -> None:
    report = {"scenario": "s", "passed": False, "ended_by": "rig_overrun", "exit_status": 3,
              "failed_side": "rig", "wall_time_s": 1.5,
              "problems": ["rig: the emulator could not hold 10 kHz on this host: ..."],
              "not_judged": ["criterion speed_rms_error_rpm"],
              "criteria": [{"name": "lost_frames", "value": 0.0, "limit": 0.0, "passed": True},
                           {"name": "speed_rms_error_rpm", "value": 120.5, "limit": 100.0,
                            "passed": False}]}
    suite = suite_of(report)
    cases = suite.findall("testcase")
    assert [c.get("name") for c in cases] == ["lost_frames", "speed_rms_error_rpm", "run"]
    assert suite.get("tests") == "3" and suite.get("failures") == "2"
    assert cases[0].find("failure") is None
    assert cases[1].find("failure").get("message") == "speed_rms_error_rpm = 120.5 (limit 100)"
    assert cases[2].find("failure").get("type") == "rig"
    assert "not judged: criterion speed_rms_error_rpm" in suite.find("system-out").text


@pytest.mark.netns
@pytest.mark.skipif(not netns.available(), reason="no private network namespace")
def test_drive_hil_run_writes_junit_beside_its_report(tmp_path: Path) -> None:
    xml = tmp_path / "junit.xml"
    r = subprocess.run([sys.executable, "-m", "drive_hil.cli", "run", "pmsm_seed", "--out",
                        str(tmp_path / "run"), "--no-plots", "--quiet", "--junit", str(xml),
                        "--set", "run.duration_s=0.3", "--set",
                        "criteria.speed_rms_error_rpm=0.001"],  # a criterion that fails
                       capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert r.returncode == 1, r.stdout + r.stderr
    root = ET.parse(xml).getroot()
    assert root.tag == "testsuites"
    (suite,) = root.findall("testsuite")
    names = {c.get("name"): c for c in suite.findall("testcase")}
    assert names["speed_rms_error_rpm"].find("failure") is not None
    assert names["lost_frames"].find("failure") is None and names["run"].find("failure") is None
    assert int(suite.get("tests")) == len(names) and suite.get("failures") == "1"


def test_a_sweep_is_one_suite_with_a_case_per_run() -> None:
    rows = [{"run": "seed=1", "passed": True},
            {"run": "seed=2", "passed": False, "problem": "controller: ended: peer_lost",
             "failed_criteria": "lost_frames, miss_rate"},
            {"run": "seed=3", "passed": False, "problem": "not run: the sweep was interrupted"}]
    suite = sweep_suite("pmsm_known", rows)
    cases = suite.findall("testcase")
    assert [c.get("name") for c in cases] == ["seed=1", "seed=2", "seed=3"]
    assert cases[0].find("failure") is None and cases[0].find("skipped") is None
    failure = cases[1].find("failure")
    assert failure.get("message") == "controller: ended: peer_lost"
    assert "failed criteria: lost_frames, miss_rate" in failure.text
    assert cases[2].find("skipped") is not None
    assert (suite.get("tests"), suite.get("failures"), suite.get("skipped")) == ("3", "1", "1")
