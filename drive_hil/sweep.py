"""``drive-hil sweep SCENARIO --grid key=v1,v2 [--grid ...] [--jobs N] --out DIR``.

Every combination of the grids is one independent ``drive-hil run`` (its own two processes,
its own private network namespace on udp_multicast, or its own node id on a shared
socketcan bus), up to ``--jobs`` at a time. Each run writes DIR/<run>/report.json; the sweep
writes DIR/summary.csv and DIR/summary.md, one row per run.
"""

from __future__ import annotations

import csv
import itertools
import json
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from pathlib import Path
from typing import Any

from drive_hil.errors import ConfigError
from drive_hil.scenario import load_scenario, parse_override


def parse_grid(items: list[str]) -> list[tuple[str, list[str]]]:
    grid = []
    for item in items:
        key, eq, values = item.partition("=")
        if not eq or not key or not values:
            raise ConfigError(f"bad --grid {item!r}: expected key=v1,v2,...")
        vals = [v.strip() for v in values.split(",") if v.strip()]
        if not vals:
            raise ConfigError(f"--grid {item!r} has no values")
        grid.append((key.strip(), vals))
    return grid


def run_name(combo: dict[str, str]) -> str:
    return "__".join(f"{k.split('.')[-1]}={v}" for k, v in combo.items()) or "base"


def sweep(scenario: str, grid_items: list[str], sets: list[str], jobs: int, out: Path,
          bus: str, lan: bool, progress: bool = False) -> list[dict[str, Any]]:
    grid = parse_grid(grid_items)
    keys = [k for k, _ in grid]
    combos = [dict(zip(keys, vals, strict=True))
              for vals in itertools.product(*(v for _, v in grid))]
    # validate every combination before starting anything: a typo fails at once
    for combo in combos:
        over = [*sets, *(f"{k}={v}" for k, v in combo.items())]
        for o in over:
            parse_override(o)
        load_scenario(scenario, over)
    out.mkdir(parents=True, exist_ok=True)

    def one(index_combo: tuple[int, dict[str, str]]) -> dict[str, Any]:
        index, combo = index_combo
        name = run_name(combo)
        run_dir = out / name
        cmd = [sys.executable, "-P", "-m", "drive_hil.cli", "run", scenario, "--out", str(run_dir),
               "--no-plots", "--quiet", "--bus", bus]
        if bus.startswith("socketcan"):
            cmd += ["--set", f"run.axis={index % 8}"]  # runs on one bus stay apart by node id
        for o in [*sets, *(f"{k}={v}" for k, v in combo.items())]:
            cmd += ["--set", o]
        if lan:
            cmd.append("--lan")
        t0 = time.monotonic()
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=3600)
        except subprocess.TimeoutExpired:  # run's own wall timeout failed: a row, not a crash
            return {"run": name, **combo, "exit_status": None, "passed": False,
                    "problem": "no end after 3600 s"}
        wall = time.monotonic() - t0
        row: dict[str, Any] = {"run": name, **combo, "exit_status": proc.returncode,
                               "wall_time_s": round(wall, 2)}
        try:
            rep = json.loads((run_dir / "report.json").read_text())
        except (OSError, ValueError):
            row["passed"] = False
            row["problem"] = (proc.stderr.strip().splitlines() or ["no report"])[-1]
            return row
        row["passed"] = bool(rep.get("passed"))
        tr = rep.get("tracking") or {}
        row["speed_rms_error_rpm"] = tr.get("speed_rms_error_rpm")
        row["speed_final_error_rpm"] = tr.get("speed_final_error_rpm")
        row["torque_ripple"] = rep.get("torque_ripple")
        for est_name, e in (rep.get("estimates") or {}).items():
            row[f"{est_name}_rel_error"] = e.get("rel_error")
        if rep.get("estimate_errors"):
            row["estimate_error_norm"] = rep["estimate_errors"].get("relative_norm")
        return row

    from tqdm import tqdm

    rows: list[dict[str, Any] | None] = [None] * len(combos)
    with ThreadPoolExecutor(max_workers=max(1, jobs)) as pool, \
            tqdm(total=len(combos), unit="run", disable=not progress, desc="sweep") as bar:
        futures = {pool.submit(one, ic): ic[0] for ic in enumerate(combos)}
        passed = 0
        for fut in as_completed(futures):
            row = fut.result()
            rows[futures[fut]] = row  # rows in grid order, whatever order they finish in
            passed += bool(row.get("passed"))
            bar.update(1)
            bar.set_postfix(passed=passed)
    done = [r for r in rows if r is not None]
    write_summary(done, out)
    return done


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
