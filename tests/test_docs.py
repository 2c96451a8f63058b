"""The docs cover every key: each key a report has is in docs/report.md, each key a scenario
takes (the shared tables and every motor kind's own) is in docs/scenarios.md."""

from __future__ import annotations

import dataclasses
import json
import re
import subprocess
import sys
import typing
from pathlib import Path
from typing import Any

import pytest

from drive_hil import motors
from drive_hil.config import Scenario
from drive_hil.host import netns

ROOT = Path(__file__).resolve().parent.parent


def _documented(doc: str) -> set[str]:
    """The names a doc gives in code spans: `key`, `[table]`, `[[table]]`, `[a.b]`, and the
    ranges `a0`..`a3`."""
    text = (ROOT / "docs" / doc).read_text()
    names = set(re.findall(r"`([A-Za-z_][A-Za-z0-9_]*)`", text))
    for table in re.findall(r"`\[\[?([A-Za-z_][A-Za-z0-9_.<>]*)\]\]?`", text):
        names |= set(table.split("."))
    for stem, lo, hi in re.findall(r"`([A-Za-z_]+)(\d)`\.\.`[A-Za-z_]+(\d)`", text):
        names |= {f"{stem}{i}" for i in range(int(lo), int(hi) + 1)}
    return names


def _fields(cls: Any, seen: set[type] | None = None) -> set[str]:
    """Every public field name of a settings dataclass and of the tables inside it."""
    seen = seen if seen is not None else set()
    if cls in seen:
        return set()
    seen.add(cls)
    names: set[str] = set()
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if f.metadata.get("internal"):
            continue
        names.add(f.name)
        for t in (hints[f.name], *typing.get_args(hints[f.name])):
            if dataclasses.is_dataclass(t) and isinstance(t, type):
                names |= _fields(t, seen)
    return names


def test_every_scenario_key_is_in_docs_scenarios() -> None:
    want = _fields(Scenario)
    for name in motors.names():
        kind = motors.get(name)
        for table in (kind.table, kind.controller_table, kind.criteria_table):
            if table is not None:
                want |= _fields(table)
    missing = sorted(want - _documented("scenarios.md"))
    assert not missing, f"docs/scenarios.md does not name: {', '.join(missing)}"


def _report_keys_in_process() -> set[str]:
    from drive_hil.api import run_in_process

    keys: set[str] = set()
    for scenario in ("pmsm_seed", "srm_trapezoid"):
        keys |= set(run_in_process(scenario, overrides=["run.duration_s=0.02"]).data)
    rt = run_in_process("pmsm_realtime", overrides=["run.duration_s=0.02", "run.floor_s=0"])
    return keys | set(rt.data)


def test_every_key_of_an_in_process_report_is_in_docs_report() -> None:
    missing = sorted(_report_keys_in_process() - _documented("report.md"))
    assert not missing, f"docs/report.md does not name: {', '.join(missing)}"


@pytest.mark.netns
@pytest.mark.skipif(not netns.available(), reason="no private network namespace")
def test_every_key_of_a_drive_hil_run_report_is_in_docs_report(tmp_path: Path) -> None:
    r = subprocess.run([sys.executable, "-m", "drive_hil.cli", "run", "srm_trapezoid", "--out",
                        str(tmp_path), "--quiet", "--set", "run.duration_s=0.02"], cwd=ROOT,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode in (0, 1), r.stderr
    keys = set(json.loads((tmp_path / "report.json").read_text()))
    missing = sorted(keys - _documented("report.md"))
    assert not missing, f"docs/report.md does not name: {', '.join(missing)}"
