"""``drive-hil sweep SCENARIO --grid key=v1,v2 [--grid ...] [--jobs N] --out DIR``.

Every combination of the grids is one independent ``drive-hil run`` (its own two processes,
its own private network namespace on udp_multicast, or its own node id on a shared
socketcan bus), up to ``--jobs`` at a time, or as tasks on a Dask cluster (``--scheduler``,
:mod:`drive_hil.cluster`). Each run writes DIR/<run>/report.json; the sweep
writes DIR/summary.csv and DIR/summary.md, one row per run.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import itertools
import json
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from drive_hil.errors import ConfigError, Interrupted
from drive_hil.scenario import load_scenario, parse_override, resolve_scenario
from drive_hil.wire.bus import parse_spec


def parse_grid(items: list[str]) -> list[tuple[str, list[str]]]:
    grid: list[tuple[str, list[str]]] = []
    for item in items:
        key, eq, values = item.partition("=")
        if not eq or not key or not values:
            raise ConfigError(f"bad --grid {item!r}: expected key=v1,v2,...")
        vals = [v.strip() for v in values.split(",") if v.strip()]
        if not vals:
            raise ConfigError(f"--grid {item!r} has no values")
        key = key.strip()
        if any(k == key for k, _ in grid):
            # two --grid of one key would collapse into one: runs lost without a word
            raise ConfigError(f"--grid {key} is given twice; give its values once: "
                              f"--grid {key}=v1,v2,...")
        repeated = sorted({v for v in vals if vals.count(v) > 1})
        if repeated:
            raise ConfigError(f"--grid {item!r}: {', '.join(repeated)} given more than once "
                              "(two runs would share one folder)")
        grid.append((key, vals))
    return grid


#: the local pool's running `drive-hil run` processes: a stopped sweep passes its signal on
_RUNNING: set[subprocess.Popen[str]] = set()
_RUNNING_LOCK = threading.Lock()


def _run_tracked(cmd: list[str], timeout: float) -> subprocess.CompletedProcess[str]:
    """``subprocess.run`` whose process a stopped sweep can signal."""
    with subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                          text=True) as proc:
        with _RUNNING_LOCK:
            _RUNNING.add(proc)
        try:
            out, err = proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.communicate()
            raise
        finally:
            with _RUNNING_LOCK:
                _RUNNING.discard(proc)
    return subprocess.CompletedProcess(cmd, proc.returncode, out, err)


def _typed(combo: dict[str, str]) -> dict[str, Any]:
    """Grid values as the scenario took them (TOML: 140 a number, true a boolean, simple a
    string), for the summary's JSON and CSV."""
    return {k: parse_override(f"{k}={v}")[1] for k, v in combo.items()}


def run_name(combo: dict[str, str]) -> str:
    return "__".join(f"{k.split('.')[-1]}={v}" for k, v in combo.items()) or "base"


@dataclass(frozen=True)
class Case:
    """One run of a sweep, everything a worker needs (picklable: it travels to Dask
    workers). ``scenario_text`` set: the worker writes it into the run folder and runs that
    file (a worker on another machine has no copy of the client's scenario file)."""

    index: int
    name: str
    combo: dict[str, str]
    scenario: str
    sets: tuple[str, ...]
    run_dir: str
    bus: str
    lan: bool
    scenario_text: str | None = None


def run_case(case: Case) -> dict[str, Any]:
    """Run one case as ``drive-hil run`` (its own two processes, its own namespace on
    udp_multicast) and return its summary row; whatever happens, a row, never an exception."""
    run_dir = Path(case.run_dir)
    scenario = case.scenario
    if case.scenario_text is not None:
        try:
            run_dir.mkdir(parents=True, exist_ok=True)
            # the same file name: a scenario without `name` is named after its file
            scenario = str(run_dir / Path(case.scenario).name)
            Path(scenario).write_text(case.scenario_text)
        except OSError as exc:
            return {"run": case.name, **_typed(case.combo), "exit_status": None,
                    "passed": False, "problem": f"cannot write {run_dir}: {exc.strerror or exc}"}
    cmd = [sys.executable, "-P", "-m", "drive_hil.cli", "run", scenario, "--out", str(run_dir),
           "--no-plots", "--quiet", "--bus", case.bus]
    if case.bus.startswith("socketcan"):
        cmd += ["--set", f"run.axis={case.index % 8}"]  # runs on one bus stay apart by node id
    for o in [*case.sets, *(f"{k}={v}" for k, v in case.combo.items())]:
        cmd += ["--set", o]
    if case.lan:
        cmd.append("--lan")
    t0 = time.monotonic()
    try:
        proc = _run_tracked(cmd, timeout=3600)
    except subprocess.TimeoutExpired:  # run's own wall timeout failed: a row, not a crash
        return {"run": case.name, **_typed(case.combo), "exit_status": None, "passed": False,
                "problem": "no end after 3600 s"}
    wall = time.monotonic() - t0
    row: dict[str, Any] = {"run": case.name, **_typed(case.combo), "exit_status": proc.returncode,
                           "wall_time_s": round(wall, 2)}
    try:
        rep = json.loads((run_dir / "report.json").read_text())
    except (OSError, ValueError):
        row["passed"] = False
        row["problem"] = (proc.stderr.strip().splitlines() or ["no report"])[-1]
        return row
    row["passed"] = bool(rep.get("passed"))
    if not row["passed"]:  # a failed row says why: its first problems and failed criteria
        failed = [c["name"] for c in (rep.get("criteria") or []) if not c.get("passed")]
        row["problem"] = "; ".join((rep.get("problems") or [])[:2]) or (
            f"criteria failed: {', '.join(failed)}" if failed else "failed")
        row["failed_criteria"] = ", ".join(failed)
    tr = rep.get("tracking") or {}
    row["speed_rms_error_rpm"] = tr.get("speed_rms_error_rpm")
    row["speed_final_error_rpm"] = tr.get("speed_final_error_rpm")
    row["torque_ripple"] = rep.get("torque_ripple")
    for est_name, e in (rep.get("estimates") or {}).items():
        row[f"{est_name}_rel_error"] = e.get("rel_error")
    return row


def plan(scenario: str, grid_items: list[str], sets: list[str], out: Path, bus: str,
         lan: bool) -> list[Case]:
    """Every combination of the grid, each validated before anything starts (a typo fails
    at once, not after an hour of runs)."""
    grid = parse_grid(grid_items)
    keys = [k for k, _ in grid]
    combos = [dict(zip(keys, vals, strict=True))
              for vals in itertools.product(*(v for _, v in grid))]
    parse_spec(bus)  # a bad bus is one line before any run starts
    names = [run_name(c) for c in combos]
    clash = sorted({n for n in names if names.count(n) > 1})
    if clash:
        raise ConfigError(f"--grid keys that end alike give runs one folder ({clash[0]}); "
                          "sweep keys whose last parts differ")
    for combo in combos:
        over = [*sets, *(f"{k}={v}" for k, v in combo.items())]
        for o in over:
            parse_override(o)
        load_scenario(scenario, over)
    path = str(resolve_scenario(scenario))
    return [Case(i, run_name(c), c, path, tuple(sets), str(out / run_name(c)), bus, lan)
            for i, c in enumerate(combos)]


def sweep(scenario: str, grid_items: list[str], sets: list[str], jobs: int, out: Path,
          bus: str, lan: bool, progress: bool = False,
          scheduler: str | None = None) -> list[dict[str, Any]]:
    """Run the grid on the local pool (``jobs`` at a time) or, with ``scheduler``, on a Dask
    cluster (:mod:`drive_hil.cluster`); write summary.csv and summary.md; return the rows
    in grid order."""
    cases = plan(scenario, grid_items, sets, out, bus, lan)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"--out {out}: cannot create it: {exc.strerror or exc}") from exc
    if scheduler is not None:
        from drive_hil.cluster import run_on_dask

        if scheduler != "local":  # workers elsewhere get the scenario itself, not a path
            text = Path(cases[0].scenario).read_text(encoding="utf-8") if cases else ""
            cases = [dataclasses.replace(c, scenario_text=text) for c in cases]
        rows = run_on_dask(cases, scheduler, progress, run_case)
    else:
        try:
            rows = run_local(cases, jobs, progress)
        except SweepInterrupted as stop:
            write_summary(stop.rows, out)  # the summary so far, then exit 128 + n
            raise
    write_summary(rows, out)
    return rows


def run_local(cases: list[Case], jobs: int, progress: bool) -> list[dict[str, Any]]:
    """The cases in a local thread pool of ``drive-hil run`` subprocesses. SIGINT or SIGTERM
    stops it: queued runs are not started, running ones get the signal and end with their
    records, and :class:`SweepInterrupted` carries the rows so far (the rest "not run")."""
    from tqdm import tqdm

    from drive_hil.runner import interruptible

    rows: list[dict[str, Any] | None] = [None] * len(cases)
    with ThreadPoolExecutor(max_workers=max(1, jobs)) as pool, \
            tqdm(total=len(cases), unit="run", disable=not progress, desc="sweep") as bar:
        futures = {pool.submit(run_case, c): c.index for c in cases}
        passed = 0
        try:
            with interruptible():
                for fut in as_completed(futures):
                    row = fut.result()
                    rows[futures[fut]] = row  # in grid order, whatever order they finish in
                    passed += bool(row.get("passed"))
                    bar.update(1)
                    bar.set_postfix(passed=passed)
        except Interrupted as stop:
            for fut in futures:
                fut.cancel()  # the queued ones never start
            with _RUNNING_LOCK:
                for proc in _RUNNING:
                    with contextlib.suppress(ProcessLookupError):
                        proc.send_signal(stop.signum)
            for fut, i in futures.items():  # the running ones end with their records
                if not fut.cancelled():
                    rows[i] = fut.result()
            done = [r if r is not None else
                    {"run": c.name, **_typed(c.combo), "exit_status": None, "passed": False,
                     "problem": "not run: the sweep was interrupted"}
                    for r, c in zip(rows, cases, strict=True)]
            raise SweepInterrupted(stop.signum, done) from None
    return [r for r in rows if r is not None]


class SweepInterrupted(Interrupted):
    """A signal stopped the sweep; ``rows``: every case's row, run or not."""

    def __init__(self, signum: int, rows: list[dict[str, Any]]) -> None:
        super().__init__(signum)
        self.rows = rows


def write_summary(rows: list[dict[str, Any]], out: Path) -> None:
    cols: list[str] = []
    for r in rows:
        for k in r:
            if k not in cols:
                cols.append(k)
    with (out / "summary.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        for r in rows:
            w.writerow(r)

    def fmt(v: Any) -> str:
        if isinstance(v, float):
            return f"{v:.4g}"
        return "" if v is None else str(v)

    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(fmt(r.get(c)) for c in cols) + " |" for r in rows]
    (out / "summary.md").write_text("\n".join(lines) + "\n")
