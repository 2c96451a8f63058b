"""JUnit XML of a report: what Jenkins, GitLab and GitHub show as test results.

One ``<testsuite>`` per run (its scenario); one ``<testcase>`` per pass criterion, failed
with the value against its limit; a run that failed for a reason beside its criteria (a
problem: the rig's overrun, a dead node, another sender) gets a ``<testcase name="run">``
that fails with the first problem; every problem line is in ``<system-out>``. The schema is
the common one (Jenkins' JUnit plugin, GitLab's reader): testsuites > testsuite > testcase >
failure | skipped, with system-out.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

from drive_hil.errors import ConfigError


def _fmt(v: Any) -> str:
    return "n/a" if v is None else f"{v:.6g}" if isinstance(v, float) else str(v)


def testsuite(report: dict[str, Any]) -> ET.Element:
    """The report as one testsuite."""
    name = str(report.get("scenario", "drive-hil"))
    suite = ET.Element("testsuite", name=name)
    cases = 0
    failures = 0
    for c in report.get("criteria", []):
        case = ET.SubElement(suite, "testcase", classname=f"drive-hil.{name}", name=c["name"])
        cases += 1
        if not c["passed"]:
            failures += 1
            limit = "unbounded" if c["limit"] is None else _fmt(c["limit"])
            ET.SubElement(case, "failure", type="criterion",
                          message=f"{c['name']} = {_fmt(c['value'])} (limit {limit})")
    problems = list(report.get("problems", []))
    run = ET.SubElement(suite, "testcase", classname=f"drive-hil.{name}", name="run")
    cases += 1
    if problems:
        failures += 1
        ET.SubElement(run, "failure", type=str(report.get("failed_side") or "run"),
                      message=problems[0]).text = "\n".join(problems)
    out = ET.SubElement(suite, "system-out")
    out.text = "\n".join([f"ended_by: {report.get('ended_by')}",
                          f"exit_status: {report.get('exit_status')}", *problems,
                          *(f"not judged: {p}" for p in report.get("not_judged", []))])
    suite.set("tests", str(cases))
    suite.set("failures", str(failures))
    suite.set("errors", "0")
    suite.set("time", _fmt(report.get("wall_time_s", 0.0)))
    return suite


def write(path: str | Path, reports: list[dict[str, Any]]) -> Path:
    """``<testsuites>`` of the reports, to ``path``."""
    root = ET.Element("testsuites", name="drive-hil")
    for rep in reports:
        root.append(testsuite(rep))
    p = Path(path)
    try:
        ET.ElementTree(root).write(p, encoding="utf-8", xml_declaration=True)
    except OSError as exc:
        raise ConfigError(f"--junit {p}: cannot write it ({exc.strerror or exc})") from exc
    return p
