"""``python -m bench.fingerprint OUT [--runs]``: what a behaviour-preserving change must keep.

For a run folder (or, with ``--runs``, the standard set: the four seed scenarios in lockstep
and both SRM sweeps, run into OUT first), prints JSON with:

- every trace.npz array's SHA-256 (the plant's trajectory, to the last bit);
- the report's measured outcome: passed, ended_by, cycles, tracking, estimates,
  torque_ripple and each criterion's value (not wall times, latencies or process ids);
- each sweep's summary.csv, without its wall-time columns.

Compare the output of two commits on the same machine: ``diff before.json after.json``.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
SEEDS = ("pmsm_seed", "pmsm_known", "srm_trapezoid", "srm_load")
SWEEPS = {
    "sweep_srm_load": ["srm_load", "--grid", "controller.update_law=known,lyapunov,gradient",
                       "--grid", "controller.commutator=simple,balanced"],
    "sweep_srm_trapezoid": ["srm_trapezoid", "--grid",
                            "controller.update_law=known,lyapunov,gradient,normalized_gradient,"
                            "least_squares,ls_forgetting"],
}
REPORT_KEYS = ("passed", "ended_by", "cycles", "sim_time_s", "tracking", "estimates",
               "torque_ripple")
WALL_COLUMNS = {"wall_time_s", "realtime_factor", "cpu_s"}


def run_folder(d: Path) -> dict[str, Any]:
    out: dict[str, Any] = {}
    trace = d / "trace.npz"
    if trace.exists():
        with np.load(trace) as z:
            out["trace"] = {k: hashlib.sha256(np.ascontiguousarray(z[k]).tobytes()).hexdigest()
                            for k in sorted(z.files)}
    rep_path = d / "report.json"
    if rep_path.exists():
        rep = json.loads(rep_path.read_text())
        out["report"] = {k: rep.get(k) for k in REPORT_KEYS}
        out["report"]["criteria"] = [(c["name"], c.get("value"), c["passed"])
                                     for c in rep.get("criteria", [])]
    summary = d / "summary.csv"
    if summary.exists():
        with summary.open() as f:
            out["summary"] = [{k: v for k, v in row.items() if k not in WALL_COLUMNS}
                              for row in csv.DictReader(f)]
        out["runs"] = {sub.name: run_folder(sub) for sub in sorted(d.iterdir())
                       if (sub / "report.json").exists()}
    return out


def standard_runs(out: Path, root: Path) -> None:
    cli = [sys.executable, "-m", "drive_hil.cli"]
    for name in SEEDS:
        subprocess.run([*cli, "run", name, "--out", str(out / name), "--no-plots", "--quiet"],
                       cwd=root, check=False)
    for name, args in SWEEPS.items():
        subprocess.run([*cli, "sweep", *args, "--out", str(out / name)], cwd=root, check=False,
                       stdout=subprocess.DEVNULL)


def main() -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.fingerprint", description=__doc__)
    ap.add_argument("out", type=Path)
    ap.add_argument("--runs", action="store_true",
                    help="first run the standard set into OUT, then fingerprint each folder")
    ap.add_argument("--root", type=Path, default=ROOT,
                    help="the checkout whose drive-hil runs (default: this one)")
    args = ap.parse_args()
    if args.runs:
        standard_runs(args.out, args.root.resolve())
        res = {name: run_folder(args.out / name) for name in (*SEEDS, *SWEEPS)}
    else:
        res = run_folder(args.out)
    print(json.dumps(res, indent=1, sort_keys=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
