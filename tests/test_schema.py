"""report.json has a versioned JSON Schema; every kind of report has the same keys and
validates (tests/conftest.py checks every report.json any test leaves behind)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import jsonschema
import pytest

from drive_hil import api
from drive_hil.report import VERDICT_KEYS, verdict_first
from drive_hil.schema import REPORT_KEYS, SCHEMA_VERSION, report_schema

from .conftest import invalid_report

ROOT = Path(__file__).resolve().parent.parent


def test_the_schema_is_draft_2020_12_and_the_cli_prints_it() -> None:
    jsonschema.Draft202012Validator.check_schema(report_schema())
    out = subprocess.run([sys.executable, "-m", "drive_hil.cli", "schema", "report"],
                         capture_output=True, text=True, timeout=120, check=True, cwd=ROOT)
    assert json.loads(out.stdout) == report_schema()
    assert tuple(REPORT_KEYS)[:len(VERDICT_KEYS)] == VERDICT_KEYS


def test_an_in_process_report_has_every_key_and_validates(tmp_path: Path) -> None:
    rep = api.run_in_process("pmsm_known", overrides=["run.duration_s=0.02"], out=tmp_path)
    assert list(rep.data) == list(REPORT_KEYS)
    assert rep["schema_version"] == SCHEMA_VERSION
    assert invalid_report(tmp_path / "report.json") is None


def test_a_minimal_report_has_the_same_keys_with_nulls(tmp_path: Path) -> None:
    minimal = verdict_first({"scenario": "pmsm_seed", "passed": False, "ended_by":
                             "emulator_failed", "problems": ["rig: the emulator wrote no "
                                                             "results"], "cycles": None})
    assert list(minimal) == list(REPORT_KEYS) and minimal["criteria"] is None
    (tmp_path / "report.json").write_text(json.dumps(minimal))
    assert invalid_report(tmp_path / "report.json") is None


@pytest.mark.parametrize(("key", "value"), [("passed", "yes"), ("failed_side", "plant"),
                                            ("cycles", 1.5), ("unknown_key", 1)])
def test_a_report_off_its_schema_fails(tmp_path: Path, key: str, value: object) -> None:
    """The check can fail: a wrong type, a value outside an enum, a key the schema lacks."""
    doc = verdict_first({"scenario": "x", "passed": False, "ended_by": "finished",
                         "problems": []})
    doc[key] = value
    path = tmp_path / "bad" / "report.json"
    path.parent.mkdir()
    path.write_text(json.dumps(doc))
    assert invalid_report(path) is not None
    path.unlink()  # (the autouse check would fail this test on it otherwise)
