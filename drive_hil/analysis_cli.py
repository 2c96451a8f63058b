"""The ``analyze`` and ``wcrt`` subcommands."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

from drive_hil.analysis.thresholds import METRICS, crossed, parse_threshold
from drive_hil.analysis.wcrt import WcrtMessage, analyse
from drive_hil.argtypes import nonneg_float, positive_float
from drive_hil.errors import ConfigError
from drive_hil.jsonout import dumps
from drive_hil.wire.protocol import MAX_AXES, cycle_time_s, load_database


def add_parsers(sub: Any, epilog: str) -> None:
    p = sub.add_parser("analyze", help="timing analysis of a CAN log (any python-can format)",
                       description="Measured cycle times, E2E states, signal ranges, "
                       "sensor-to-command latency and exact bus load of a CAN log "
                       "(BLF, ASC, candump -L .log, CSV, MF4, TRC), from drive-hil or any "
                       "other tool.", epilog=epilog)
    p.add_argument("log", help="the log file")
    p.add_argument("--dbc", default=None,
                   help="DBC file (default dbc/drive.dbc, or dbc/drive_fd.dbc for a log with "
                        "CAN FD frames)")
    p.add_argument("--bitrate", type=positive_float, default=1_000_000,
                   help="nominal bitrate [bit/s]")
    p.add_argument("--data-bitrate", type=positive_float, default=None,
                   help="CAN FD data-phase bitrate [bit/s] (default: the nominal)")
    p.add_argument("--cycle-us", type=positive_float, default=None,
                   help="the control period of the run [us], for the frames that follow it "
                        "(default: the DBC's GenMsgCycleTimeUs)")
    p.add_argument("--cycle-tolerance", type=positive_float, default=0.5,
                   help="relative bound of a cycle-time violation (default 0.5)")
    p.add_argument("--deadline-us", type=positive_float, default=None,
                   help="latency deadline [us] (default: one control period)")
    p.add_argument("--wcrt", action="store_true",
                   help="add the analytical worst-case response time per message and flag "
                        "measured responses above it")
    p.add_argument("--jitter-us", type=nonneg_float, default=0.0,
                   help="queuing jitter for --wcrt")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--out", default=None, help="write PNG plots and summary.md here")
    p.add_argument("--strict", action="store_true",
                   help="refuse a log that is cut short (exit 2) instead of analysing what it "
                        "holds with a warning")
    p.add_argument("--fail-on", action="append", default=[], metavar="EXPR",
                   help="exit 1 when METRIC OP VALUE holds, e.g. deadline_misses>0, "
                        "bus_load>0.7, e2e_errors>0; repeatable. Metrics: "
                        + ", ".join(METRICS))
    p.add_argument("--junit", default=None, metavar="FILE",
                   help="also write the thresholds as JUnit XML (one testcase each)")

    p = sub.add_parser("wcrt", help="worst-case response times of the DBC's message set",
                       description="Worst-case response time of every message by the revised "
                       "CAN schedulability analysis (Davis, Burns, Bril, Lukkien 2007), with "
                       "worst-case bit stuffing.", epilog=epilog)
    p.add_argument("--dbc", default=None, help="DBC file (default dbc/drive.dbc)")
    p.add_argument("--bitrate", type=positive_float, default=None,
                   help="(nominal) bitrate [bit/s] (default: the scenario's run.bitrate, "
                        "else 1000000)")
    p.add_argument("--data-bitrate", type=positive_float, default=None,
                   help="CAN FD data-phase bitrate [bit/s] (default: the scenario's "
                        "run.data_bitrate for an FD scenario, else the nominal)")
    p.add_argument("--fd", action="store_true",
                   help="the FD wire contract (dbc/drive_fd.dbc); --scenario takes it from "
                        "run.frame_format")
    p.add_argument("--axes", type=int, default=1, help="drives on the bus (1..8, default 1)")
    p.add_argument("--jitter-us", type=nonneg_float, default=0.0,
                   help="queuing jitter of every message")
    p.add_argument("--scenario", default=None,
                   help="take periods from this scenario (control, status, estimates)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")


def message_set(db: Any, axes: int, jitter_s: float, periods: dict[str, float] | None
                ) -> list[WcrtMessage]:
    """The periodic messages of ``axes`` drives; with ``periods`` (from a scenario) only
    the messages it names."""
    if not 1 <= axes <= MAX_AXES:
        raise ConfigError(f"--axes must be within 1..{MAX_AXES}")
    msgs = []
    for m in db.messages:
        if periods is not None and m.name not in periods:
            continue
        period = (periods or {}).get(m.name) or cycle_time_s(m)
        if not period:
            continue
        for a in range(axes):
            name = m.name if axes == 1 else f"{m.name}/axis{a}"
            msgs.append(WcrtMessage(name, m.frame_id | a, m.length, period, jitter_s,
                                    extended=m.is_extended_frame, fd=bool(m.is_fd)))
    return msgs


def scenario_periods(path: str) -> tuple[dict[str, float], Any]:
    """The periods of the frames a scenario sends, and its run table."""
    from drive_hil.dbcout import frame_periods
    from drive_hil.scenario import load_scenario

    sc = load_scenario(path)
    return frame_periods(sc, sent_only=True), sc.run


def run_wcrt(args: argparse.Namespace) -> int:
    periods, run = scenario_periods(args.scenario) if args.scenario else (None, None)
    fd = args.fd or (run is not None and run.frame_format == "fd")
    bitrate = args.bitrate or (run.bitrate if run is not None else 1_000_000.0)
    data_bitrate = args.data_bitrate or (run.data_bitrate if run is not None and fd else None)
    db = load_database(args.dbc, "fd" if fd else "classic")
    res = analyse(message_set(db, args.axes, args.jitter_us * 1e-6, periods), bitrate,
                  data_bitrate=data_bitrate if fd else None)
    res["axes"] = args.axes
    res["frame_format"] = "fd" if fd else "classic"
    if args.json:
        print(dumps(res))
    else:
        verdict = "schedulable" if res["schedulable"] else "NOT schedulable"
        rate = (f"CAN FD {bitrate / 1e3:.0f} kbit/s / {(data_bitrate or bitrate) / 1e6:g} "
                f"Mbit/s data" if fd else f"bitrate {bitrate / 1e3:.0f} kbit/s")
        print(f"{rate}, {args.axes} axis(es), utilization "
              f"{res['utilization']:.3f}: {verdict}")
        print(f"  {'message':<28} {'id':>6} {'period us':>10} {'C us':>8} {'WCRT us':>10}")
        for name, m in res["messages"].items():
            w = "unbounded" if m["wcrt_s"] is None else f"{m['wcrt_s'] * 1e6:.1f}"
            print(f"  {name:<28} {m['id']:>#6x} {m['period_s'] * 1e6:>10.1f} "
                  f"{m['c_s'] * 1e6:>8.1f} {w:>10}{'' if m['schedulable'] else '  MISS'}")
    return 0 if res["schedulable"] else 1


def measured_response(t: np.ndarray, period: float, c_s: float) -> float | None:
    """Worst response seen in a log, estimated from arrival times alone: the instance that
    arrived latest against a strictly periodic release grid anchored on the earliest
    arrival, plus one frame time (the earliest instance took at least C)."""
    if t.size < 2:
        return None
    k = np.round((t - t[0]) / period)
    delay = (t - t[0]) - k * period
    return float(delay.max() - delay.min() + c_s)


def _wcrt_of_log(res: dict[str, Any], fr: Any, db: Any, args: argparse.Namespace,
                 cyc: float | None) -> None:
    """--wcrt: the message set's bounds beside each message's measured worst response."""
    axes = sorted({int(m["id"]) & 7 for m in res["messages"].values()}) or [0]
    present = {name.split("/")[0] for name in res["messages"]}
    periods = {m.name: (cyc if cyc and m.name in ("VoltageCommand", "EncoderSample",
                                                   "PhaseCurrents", "SensorSample")
                        else None)
               or cycle_time_s(m) for m in db.messages if m.name in present}
    w = analyse(message_set(db, max(axes) + 1, args.jitter_us * 1e-6,
                            {k: v for k, v in periods.items() if v}), args.bitrate,
                data_bitrate=args.data_bitrate)
    res["wcrt"] = {"utilization": w["utilization"], "schedulable": w["schedulable"]}
    order = np.argsort(fr.t)
    ts, ids = fr.t[order], fr.id[order]
    for name, m in res["messages"].items():
        bound = w["messages"].get(name)
        if bound is None:
            continue
        meas = measured_response(ts[ids == m["id"]], bound["period_s"], bound["c_s"])
        m["wcrt"] = {"bound_s": bound["wcrt_s"], "measured_s": meas,
                     "exceeds_bound": bool(meas is not None and bound["wcrt_s"] is not None
                                           and meas > bound["wcrt_s"])}
    res["wcrt"]["exceeded"] = [n for n, m in res["messages"].items()
                               if m.get("wcrt", {}).get("exceeds_bound")]


def run_analyze(args: argparse.Namespace) -> int:
    from drive_hil.analysis.analyze import analyze
    from drive_hil.analysis.logs import read_log

    thresholds = [parse_threshold(x) for x in args.fail_on]
    fr = read_log(args.log)
    if fr.truncated is not None and args.strict:
        raise ConfigError(f"{fr.truncated} (--strict)")
    if len(fr) == 0:
        raise ConfigError(f"{args.log}: the log holds no frames")
    # no --dbc: the FD wire contract for a log with FD frames, else the classic one
    db = load_database(args.dbc, "fd" if args.dbc is None and fr.fd.any() else "classic")
    cyc = args.cycle_us * 1e-6 if args.cycle_us else None
    res = analyze(fr, db, args.bitrate, args.data_bitrate, args.cycle_tolerance,
                  args.deadline_us * 1e-6 if args.deadline_us else None, cyc)
    res["log"] = str(args.log)
    res["truncated"] = fr.truncated
    if fr.truncated is not None:
        print(f"drive-hil: analyze: warning: {fr.truncated}", file=sys.stderr)
    if args.wcrt:
        _wcrt_of_log(res, fr, db, args, cyc)
    if args.out:
        from drive_hil.analysis.report_out import write_outputs

        res["outputs"] = [str(p) for p in write_outputs(res, fr, db, Path(args.out))]
    failures = crossed(res, thresholds)
    res["fail_on"] = {"thresholds": [str(th) for th in thresholds], "crossed": failures}
    if args.junit:
        from drive_hil import junit

        junit.write_suites(args.junit, [junit.analyze_suite(str(args.log),
                                                            res["fail_on"]["thresholds"],
                                                            failures)])
    if args.json:
        res.pop("bus_load_windows", None) if not args.out else None
        print(dumps(res))
    else:
        from drive_hil.analysis.report_out import summary_markdown

        print(summary_markdown(res))
    for line in failures:
        print(f"drive-hil: analyze: threshold crossed: {line}", file=sys.stderr)
    return 1 if failures else 0
