"""The ``drive-hil`` command line.

Exit status: 0 when the scenario's pass criteria hold (or the subcommand succeeded), 1 when
they fail, 2 for a usage or configuration error (one clear line, no traceback).
"""

from __future__ import annotations

import argparse
import os
import re
import sys
from pathlib import Path
from typing import Any, NoReturn

from drive_hil.argtypes import positive_float, positive_int
from drive_hil.errors import HilError, Interrupted, did_you_mean
from drive_hil.jsonout import dumps

EPILOG = "Exit status: 0 pass, 1 fail, 2 usage or configuration error."


class _Parser(argparse.ArgumentParser):
    """Usage errors in one line (the usage itself is one --help away)."""

    def error(self, message: str) -> NoReturn:
        m = re.match(r"argument .*: invalid choice: '([^']*)' \(choose from (.*)\)$", message)
        if m:  # a typo: the closest choice first
            choices = re.findall(r"'([^']*)'", m.group(2))
            message = f"{message}; {did_you_mean(m.group(1), choices).strip()}".rstrip("; ")
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _common(p: argparse.ArgumentParser, out_default: str = "runs/latest") -> None:
    p.add_argument("scenario", help="scenario TOML file, or the name of a packaged scenario "
                   "(drive-hil scenarios lists them)")
    p.add_argument("--mode", choices=["lockstep", "realtime"], default=None,
                   help="run.mode of the scenario (the same as --set run.mode=...)")
    p.add_argument("--bus", default="auto",
                   help="bus spec INTERFACE:CHANNEL[,key=value...], e.g. socketcan:vcan0, "
                        "udp_multicast:239.74.163.2; 'auto' (default) picks socketcan:vcan0 "
                        "where it is up, else udp_multicast")
    p.add_argument("--out", default=out_default, help=f"output directory (default {out_default})")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scenario key (dotted path, TOML value); repeatable")
    p.add_argument("--lan", action="store_true",
                   help="allow udp_multicast frames onto the network (default: loopback only)")


def build_parser(analysis: bool = True) -> argparse.ArgumentParser:
    """The parser; without ``analysis`` (a node process) it lacks analyze and wcrt, whose
    modules a node does not need."""
    ap = _Parser(
        prog="drive-hil",
        description="Hardware-in-the-loop electric-drive emulator over CAN.",
        epilog=EPILOG,
    )
    from drive_hil import __version__

    ap.add_argument("--version", action="version", version=f"drive-hil {__version__}")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")

    sub.add_parser("scenarios", help="list the packaged scenarios",
                   description="List the scenarios shipped with drive-hil, usable by name "
                   "from any folder (drive-hil run pmsm_seed).", epilog=EPILOG)

    p = sub.add_parser("schema", help="the JSON Schema of report.json",
                       description="Print the versioned JSON Schema (draft 2020-12) that every "
                       "report.json validates against (docs/report.md explains the keys).",
                       epilog=EPILOG)
    p.add_argument("document", choices=["report"], help="which file's schema")

    p = sub.add_parser("run", help="run a scenario: emulator and controller as two processes",
                       description="Start the emulator and the controller as two OS processes "
                       "on one bus, record every frame, write report.json and plots.",
                       epilog=EPILOG)
    _common(p)
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--wall-timeout", type=positive_float, default=600.0, metavar="S",
                   help="kill both processes after S seconds of wall time (default 600)")
    p.add_argument("--quiet", action="store_true", help="print only the verdict line")
    p.add_argument("--json", action="store_true",
                   help="print report.json on stdout instead of the summary (for CI)")
    p.add_argument("--junit", default=None, metavar="FILE",
                   help="also write the verdict as JUnit XML (one testcase per criterion), "
                        "for Jenkins, GitLab and GitHub")
    p.add_argument("--netns", default=None, metavar="NAME",
                   help="udp_multicast: run in the named network namespace NAME (made and "
                        "removed by the run unless it exists), so that a live view can join "
                        "it: ip netns exec NAME python -m can.viewer -i udp_multicast "
                        "-c 239.74.163.2 (needs root)")

    p = sub.add_parser("emulator", help="run the plant emulator node alone",
                       description="Run the emulator node alone, e.g. against a foreign "
                       "controller; it waits for the first command up to "
                       "run.startup_timeout_s.", epilog=EPILOG)
    _common(p)
    p.add_argument("--progress", action="store_true", help="show a progress bar")
    p.add_argument("--report", action="store_true",
                   help="also write DIR/report.json with the scenario's criteria and exit 0/1 "
                        "by them (for a foreign controller; drive-hil run does this itself)")

    p = sub.add_parser("controller", help="run the controller node alone",
                       description="Run drive-hil's controller node alone, e.g. against a "
                       "foreign emulator or a real drive.", epilog=EPILOG)
    _common(p)

    p = sub.add_parser("vcan", help="create (up) or remove (down) a virtual CAN interface",
                       description="Load the vcan module and create a virtual SocketCAN "
                       "interface (needs root), or remove it.", epilog=EPILOG)
    p.add_argument("action", choices=["up", "down"])
    p.add_argument("--name", default="vcan0", help="interface name (default vcan0)")
    p.add_argument("--txqueuelen", type=positive_int, default=1000,
                   help="transmit queue length (default 1000: a 10 kHz loop needs more than "
                        "the kernel's default of 10)")

    p = sub.add_parser("vm", help="run a command inside a VM with real SocketCAN (vcan0)",
                       description="Boot a small VM (virtme-ng, qemu, a kernel with vcan) over "
                       "this filesystem, create vcan0, run CMD there and pass back its exit "
                       "status. Example: drive-hil vm -- pytest tests/transport "
                       "--bus socketcan:vcan0", epilog=EPILOG)
    p.add_argument("--rwdir", action="append", default=[], metavar="DIR",
                   help="another directory the guest may write (the working directory is)")
    p.add_argument("--kvm", action="store_true", help="use KVM (default: TCG emulation)")
    p.add_argument("--timeout", type=positive_float, default=1800.0, metavar="S",
                   help="stop the VM after S seconds (default 1800)")
    p.add_argument("cmd", nargs=argparse.REMAINDER, help="-- CMD ARGS...")

    p = sub.add_parser("sweep", help="run a scenario over a grid of settings, in parallel",
                       description="Run every combination of the --grid values as an "
                       "independent two-process run (each isolated on its own namespace or "
                       "node id), and write DIR/summary.csv and DIR/summary.md.",
                       epilog=EPILOG)
    p.add_argument("scenario", help="scenario TOML file")
    p.add_argument("--grid", action="append", default=[], metavar="KEY=V1,V2,...",
                   help="a scenario key and its values; repeatable (the product is run)")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                   help="an override for every run")
    p.add_argument("--jobs", type=positive_int, default=2,
                   help="runs at the same time (default 2)")
    p.add_argument("--json", action="store_true",
                   help="print the summary rows as JSON on stdout (for CI)")
    p.add_argument("--no-progress", action="store_true",
                   help="no progress bar (it is shown on a terminal)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="run on a Dask cluster: a scheduler address (tcp://host:8786) or "
                        "'local' for a LocalCluster here (needs drive-hil[cluster]; "
                        "docs/cluster.md); default: the local pool of --jobs")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--junit", default=None, metavar="FILE",
                   help="also write the runs as JUnit XML (one testcase per run)")
    p.add_argument("--bus", default="auto", help="bus spec for every run (default auto)")
    p.add_argument("--lan", action="store_true", help="allow udp_multicast onto the network")

    p = sub.add_parser("describe", help="the datasheet of a scenario: motor, inverter, "
                       "sensors, timing, conventions",
                       description="The resolved motor, inverter, sensor and timing "
                       "parameters with units, the frame periods and the conventions a "
                       "controller written from the DBC needs (the same block is "
                       "report.json's datasheet).", epilog=EPILOG)
    p.add_argument("scenario", help="scenario file or packaged name")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scenario key; repeatable")
    fmt = p.add_mutually_exclusive_group()
    fmt.add_argument("--json", action="store_true", help="as JSON")
    fmt.add_argument("--markdown", action="store_true", help="as a Markdown page")

    p = sub.add_parser("dbc", help="the wire contract (DBC) with a scenario's cycle times",
                       description="Write the DBC of a scenario's wire contract (classic or "
                       "FD) with its true cycle times: GenMsgCycleTime in whole ms where the "
                       "period is one, else 0, and GenMsgCycleTimeUs exact (docs/protocol.md).",
                       epilog=EPILOG)
    p.add_argument("--scenario", default=None,
                   help="scenario file or packaged name (default: the shipped DBC as it is)")
    p.add_argument("-o", "--output", default=None, metavar="FILE",
                   help="write here (default: standard output)")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scenario setting first (repeatable), e.g. "
                        'run.frame_format="fd" or run.control_period_s=2e-4')

    p = sub.add_parser("doctor", help="what real time this host holds: timer and I/O floors",
                       description="Measure this host's timer floor (a bare absolute-deadline "
                       "sleep loop, compiled and Python, with and without SCHED_FIFO where "
                       "permitted) and the I/O floor on udp_multicast (the emulator's I/O in "
                       "C against a partner) at each rate, and print the rates a real-time run "
                       "holds here (late on at most run.max_overrun_rate of the ticks).",
                       epilog=EPILOG)
    p.add_argument("--bus", default="udp_multicast:239.74.163.2",
                   help="the bus of the I/O floor (udp_multicast: measured in a private "
                        "namespace; other buses: the timer floor only)")
    p.add_argument("--seconds", type=positive_float, default=1.0, metavar="S",
                   help="seconds per measurement (default 1)")
    p.add_argument("--rates", default="1000,2000,5000,10000,20000", metavar="HZ,...",
                   help="control rates to measure (default 1, 2, 5, 10, 20 kHz)")
    p.add_argument("--json", action="store_true", help="as JSON")
    p.add_argument("--fmu", default=None, metavar="FMU",
                   help="also the floor of an FMU plant (a .fmu, or builtin:pmsm): a Python "
                        "deadline loop that steps it once per tick (docs/fmu.md)")

    if analysis:
        from drive_hil.analysis_cli import add_parsers

        add_parsers(sub, EPILOG)
    for name, parser in sub.choices.items():
        parser.set_defaults(func=_doctor if name == "doctor" else COMMANDS[name])
    return ap


def main(argv: list[str] | None = None) -> int:
    args_list = list(sys.argv[1:] if argv is None else argv)
    node = args_list[:1] in (["emulator"], ["controller"])
    if node:  # a node: signals from its start
        import signal

        from drive_hil.signals import NODE, STOP_SIGNALS

        NODE.install()
        # drive-hil run starts its nodes with these blocked: what came meanwhile lands now
        signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)
        # a node writes spool files, never a log: python-can's MF4 writer (asammdf, pandas:
        # most of a second of start-up) is kept out of the process before `import can`
        sys.modules.setdefault("asammdf", None)  # type: ignore[arg-type]
    try:  # a Ctrl-C while the parser is built is an interrupt too, not a traceback
        args = build_parser(analysis=not node).parse_args(args_list)
        return _dispatch(args, args_list)
    except HilError as exc:
        print(f"drive-hil: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("drive-hil: interrupted", file=sys.stderr)
        return 130
    except Interrupted as stop:
        print("drive-hil: interrupted", file=sys.stderr)
        return 128 + stop.signum
    except BrokenPipeError:  # output piped into head and the like
        sys.stderr.close()
        return 0


def _dispatch(args: argparse.Namespace, argv: list[str]) -> int:
    func = args.func
    return int(func(args, argv))


def _analyze(args: argparse.Namespace, argv: list[str]) -> int:
    from drive_hil import analysis_cli as acli

    return acli.run_analyze(args)


def _wcrt(args: argparse.Namespace, argv: list[str]) -> int:
    from drive_hil import analysis_cli as acli

    return acli.run_wcrt(args)


def _sweep(args: argparse.Namespace, argv: list[str]) -> int:
    from drive_hil.sweep import SweepInterrupted, sweep

    try:
        rows = sweep(args.scenario, args.grid, args.sets, args.jobs, Path(args.out), args.bus,
                     args.lan, progress=sys.stderr.isatty() and not args.no_progress,
                     scheduler=args.scheduler)
    except SweepInterrupted as stop:
        _sweep_junit(args, stop.rows)
        ran = sum(1 for r in stop.rows if not str(r.get("problem", "")).startswith("not run"))
        print(f"drive-hil: sweep interrupted: {ran}/{len(stop.rows)} runs done -> "
              f"{Path(args.out) / 'summary.md'}", file=sys.stderr)
        return 128 + stop.signum
    _sweep_junit(args, rows)
    ok = sum(1 for r in rows if r.get("passed"))
    if args.json:
        print(dumps({"passed": ok == len(rows), "runs": len(rows), "runs_passed": ok,
                     "summary_csv": str(Path(args.out) / "summary.csv"), "rows": rows}))
    else:
        print(f"drive-hil: sweep {ok}/{len(rows)} passed -> {Path(args.out) / 'summary.md'}")
    return 0 if ok == len(rows) else 1


def _sweep_junit(args: argparse.Namespace, rows: list[dict[str, Any]]) -> None:
    if args.junit:
        from drive_hil import junit

        junit.write_suites(args.junit, [junit.sweep_suite(Path(args.scenario).stem, rows)])


def _describe(args: argparse.Namespace, argv: list[str]) -> int:
    from drive_hil.describe import as_markdown, as_text, datasheet
    from drive_hil.scenario import load_scenario

    sheet = datasheet(load_scenario(args.scenario, args.sets))
    sys.stdout.write(dumps(sheet) + "\n" if args.json
                     else as_markdown(sheet) if args.markdown else as_text(sheet))
    return 0


def _dbc(args: argparse.Namespace, argv: list[str]) -> int:
    from drive_hil.dbcout import write_dbc
    from drive_hil.scenario import load_scenario

    if args.sets and args.scenario is None:
        raise HilError("dbc --set changes a scenario: name one with --scenario")
    sc = load_scenario(args.scenario, args.sets) if args.scenario is not None else None
    sys.stdout.write(write_dbc(sc, args.output))
    return 0


def _schema(args: argparse.Namespace, argv: list[str]) -> int:
    import json

    from drive_hil.schema import report_schema

    print(json.dumps(report_schema(), indent=2))
    return 0


def _scenarios(args: argparse.Namespace, argv: list[str]) -> int:
    from drive_hil.scenario import load_scenario, packaged_scenarios

    for name, path in packaged_scenarios().items():
        print(f"{name:<16} {load_scenario(path).description}")
    return 0


def _vcan(args: argparse.Namespace, argv: list[str]) -> int:
    from drive_hil.host.vcan import vcan_down, vcan_up

    if args.action == "up":
        vcan_up(args.name, args.txqueuelen)
        print(f"drive-hil: {args.name} is up")
    else:
        vcan_down(args.name)
        print(f"drive-hil: {args.name} removed")
    return 0


def _vm(args: argparse.Namespace, argv: list[str]) -> int:
    from drive_hil.host.vm import run_in_vm

    cmd = args.cmd[1:] if args.cmd[:1] == ["--"] else args.cmd
    return run_in_vm(cmd, rwdirs=args.rwdir, kvm=args.kvm, timeout_s=args.timeout)


def _scenario_command(args: argparse.Namespace, argv: list[str]) -> int:
    """run, emulator and controller: a scenario on a bus."""
    from drive_hil import runner
    from drive_hil.scenario import load_scenario
    from drive_hil.wire.bus import parse_spec

    if args.mode is not None:  # --mode is --set run.mode=..., passed on to the node processes
        args.sets = [*args.sets, f'run.mode="{args.mode}"']
    sc = load_scenario(args.scenario, args.sets)
    spec = parse_spec(args.bus)
    out = Path(args.out)
    if args.command == "emulator":
        return runner.run_emulator_process(sc, spec, out, args.lan, args.progress, args.report)
    if args.command == "controller":
        return runner.run_controller_process(sc, spec, out, args.lan)
    if Path(sc.run.log_file).suffix.lower() != ".mf4":
        # python-can loads its MF4 writer (asammdf, pandas: half a second here, most of a
        # minute in an emulated VM) with its other writers: only a run that writes MF4 needs it
        sys.modules.setdefault("asammdf", None)  # type: ignore[arg-type]
    if args.netns is not None and not spec.is_multicast:
        raise HilError(f"--netns is for udp_multicast; {spec} is not (socketcan needs no "
                       "namespace: candump it directly)")
    if args.netns is not None and not os.environ.get("DRIVE_HIL_IN_NETNS"):
        return runner.reexec_in_namespace(_replace_bus(list(argv), str(spec)),
                                          named=args.netns)
    if runner.needs_namespace(spec, args.lan):
        # same command, resolved bus, inside a private namespace
        return runner.reexec_in_namespace(_replace_bus(list(argv), str(spec)))
    import signal

    # run_scenario takes SIGINT and SIGTERM for the run and puts these back after: a stop
    # signal that comes once the run is judged (a group Ctrl-C, late) is ignored
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, signal.SIG_IGN)
    report = runner.run_scenario(sc, spec, out, args.sets, args.lan, not args.no_plots,
                                 sys.stderr.isatty(), args.wall_timeout)
    if args.junit:
        from drive_hil import junit

        junit.write(args.junit, [report])
    if report.get("record_error"):  # a full disk: one line, whichever process met it
        print(f"drive-hil: error: "
              f"{runner.disk_line(report['record_error'], report['report_written'], out)}",
              file=sys.stderr)
    elif args.json:
        print(dumps(report))
    else:
        _print_summary(report, out, args.quiet)
    status = report.get("exit_status")
    return int(status) if status is not None else 0 if report.get("passed") else 1


#: subcommand -> its function (set on each subparser with set_defaults)
COMMANDS = {"analyze": _analyze, "wcrt": _wcrt, "sweep": _sweep, "describe": _describe,
            "dbc": _dbc, "scenarios": _scenarios, "schema": _schema, "vcan": _vcan, "vm": _vm,
            "run": _scenario_command, "emulator": _scenario_command,
            "controller": _scenario_command}


def _doctor(args: argparse.Namespace, argv: list[str]) -> int:
    from drive_hil import doctor, runner
    from drive_hil.wire.bus import parse_spec

    try:
        rates = tuple(int(r) for r in args.rates.split(","))
    except ValueError:
        raise HilError(f"--rates {args.rates!r}: expected whole numbers of Hz, "
                       "comma-separated") from None
    if not rates or any(r <= 0 or r > 100_000 for r in rates):
        raise HilError(f"--rates {args.rates!r}: each rate within 1..100000 Hz")
    spec = parse_spec(args.bus)
    io = spec.is_multicast
    if io and runner.needs_namespace(spec, False):  # the I/O floor stays on this machine
        return runner.reexec_in_namespace(_replace_bus(list(argv), str(spec)))
    res = doctor.measure(rates, args.seconds, io=io, fmu=args.fmu)
    res["bus"] = str(spec)
    sys.stdout.write(dumps(res) + "\n" if args.json else doctor.as_text(res))
    return 0


def _replace_bus(argv: list[str], spec: str) -> list[str]:
    out, skip = [], False
    for a in argv:
        if skip:
            skip = False
            continue
        if a == "--bus":
            skip = True
            continue
        if a.startswith("--bus="):
            continue
        out.append(a)
    return [*out, "--bus", spec]


def _print_summary(report: dict, out: Path, quiet: bool) -> None:
    verdict = ("INTERRUPTED" if report.get("ended_by") == "interrupted"
               else "PASS" if report.get("passed") else "FAIL")
    if not quiet:
        for c in (report.get("criteria") or []):
            v = c["value"]
            vs = "n/a" if v is None else f"{v:.4g}"
            lim = "-" if c["limit"] is None else f"{c['limit']:.4g}"
            print(f"  {'ok  ' if c['passed'] else 'FAIL'} {c['name']:<24} {vs:>10}  (limit {lim})")
        lat = report.get("latency_us") or {}
        if lat.get("p50") is not None:
            print(f"  latency p50/p99/max: {lat['p50']:.1f} / {lat['p99']:.1f} / "
                  f"{lat['max']:.1f} us; cycles {report.get('cycles')}, "
                  f"wall {report.get('wall_time_s')} s, bus {report.get('bus')}")
        for p in (report.get("problems") or []):
            print(f"  problem: {p}")
    print(f"drive-hil: {verdict} {report.get('scenario')} -> {out / 'report.json'}")


if __name__ == "__main__":
    sys.exit(main())
