"""JUnit XML: what Jenkins, GitLab and GitHub show as test results.

- ``drive-hil run --junit``: one ``<testsuite>`` per run (its scenario); one ``<testcase>``
  per pass criterion, failed with the value against its limit; a run that failed for a
  reason beside its criteria (a problem: the rig's overrun, a dead node, another sender)
  gets a ``<testcase name="run">`` that fails with the first problem; every problem line is
  in ``<system-out>``.
- ``drive-hil sweep --junit``: one testsuite, one testcase per run of the grid, failed with
  the row's reason and failed criteria, skipped when the sweep was stopped before it ran.
- ``drive-hil analyze --fail-on ... --junit``: one testsuite, one testcase per threshold.

The schema is the common one (Jenkins' JUnit plugin, GitLab's reader): testsuites >
testsuite > testcase > failure | skipped, with system-out.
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
    for c in (report.get("criteria") or []):
        case = ET.SubElement(suite, "testcase", classname=f"drive-hil.{name}", name=c["name"])
        cases += 1
        if not c["passed"]:
            failures += 1
            limit = "unbounded" if c["limit"] is None else _fmt(c["limit"])
            ET.SubElement(case, "failure", type="criterion",
                          message=f"{c['name']} = {_fmt(c['value'])} (limit {limit})")
    problems = list(report.get("problems") or [])
    run = ET.SubElement(suite, "testcase", classname=f"drive-hil.{name}", name="run")
    cases += 1
    if problems:
        failures += 1
        ET.SubElement(run, "failure", type=str(report.get("failed_side") or "run"),
                      message=problems[0]).text = "\n".join(problems)
    out = ET.SubElement(suite, "system-out")
    out.text = "\n".join([f"ended_by: {report.get('ended_by')}",
                          f"exit_status: {report.get('exit_status')}", *problems,
                          *(f"not judged: {p}" for p in (report.get("not_judged") or []))])
    suite.set("tests", str(cases))
    suite.set("failures", str(failures))
    suite.set("errors", "0")
    suite.set("time", _fmt(report.get("wall_time_s") or 0.0))
    return suite


def _counted(suite: ET.Element) -> ET.Element:
    cases = suite.findall("testcase")
    suite.set("tests", str(len(cases)))
    suite.set("failures", str(sum(c.find("failure") is not None for c in cases)))
    suite.set("skipped", str(sum(c.find("skipped") is not None for c in cases)))
    suite.set("errors", "0")
    return suite


def sweep_suite(scenario: str, rows: list[dict[str, Any]]) -> ET.Element:
    """A sweep as one testsuite: a testcase per run, named after its grid point."""
    suite = ET.Element("testsuite", name=f"sweep {scenario}")
    for row in rows:
        case = ET.SubElement(suite, "testcase", classname=f"drive-hil.sweep.{scenario}",
                             name=str(row["run"]))
        problem = str(row.get("problem") or "")
        if problem.startswith("not run"):
            ET.SubElement(case, "skipped", message=problem)
        elif not row.get("passed"):
            failed = row.get("failed_criteria") or ""
            ET.SubElement(case, "failure", type="run", message=problem or "failed").text = (
                f"{problem}\nfailed criteria: {failed}" if failed else problem)
    return _counted(suite)


def analyze_suite(log: str, thresholds: list[str], crossed: list[str]) -> ET.Element:
    """``drive-hil analyze --fail-on``: a testcase per threshold, failed where crossed."""
    suite = ET.Element("testsuite", name=f"analyze {log}")
    for th in thresholds:
        case = ET.SubElement(suite, "testcase", classname="drive-hil.analyze", name=th)
        hit = next((line for line in crossed if line.startswith(f"{th}:")), None)
        if hit is not None:
            ET.SubElement(case, "failure", type="threshold", message=hit)
    return _counted(suite)


def write(path: str | Path, reports: list[dict[str, Any]]) -> Path:
    """``<testsuites>`` of the reports, to ``path``."""
    return write_suites(path, [testsuite(rep) for rep in reports])


def write_suites(path: str | Path, suites: list[ET.Element]) -> Path:
    """``<testsuites>`` of these suites, to ``path``."""
    root = ET.Element("testsuites", name="drive-hil")
    for suite in suites:
        root.append(suite)
    p = Path(path)
    try:
        ET.ElementTree(root).write(p, encoding="utf-8", xml_declaration=True)
    except OSError as exc:
        raise ConfigError(f"--junit {p}: cannot write it ({exc.strerror or exc})") from exc
    return p
