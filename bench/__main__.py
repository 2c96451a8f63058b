"""``python -m bench [--quick] [--name NAME]``: drive-hil's benchmarks, side by side with peers.

Every figure is the median of several repetitions (with min and max), each measured in this
one launch next to its baseline, so ratios hold on a noisy machine. Results go to
``bench/results/NAME.json`` (default ``latest``) and the generated tables into
``docs/performance.md`` between its bench markers. udp_multicast sections run inside a
private network namespace: the command re-runs itself there (as ``drive-hil run`` does).
``--axes-only SPEC`` runs section 4 alone on any bus, with and without
``run.receive_filters`` (``drive-hil vm -- python -m bench --axes-only socketcan:vcan0``),
into ``bench/results/axes_<interface>.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from importlib import metadata
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "bench" / "results"
DOC = ROOT / "docs" / "performance.md"
GROUP = "udp_multicast:239.74.163.2"
#: the lockstep loop measured with a blocking receive too (the default busy-polls 50 us)
BUSY_POLL_US = 0.0


def stats(samples: list[float]) -> dict[str, float]:
    return {"median": statistics.median(samples), "min": min(samples), "max": max(samples),
            "n": len(samples)}


def repeat(fn: Callable[[], float], reps: int) -> dict[str, float]:
    return stats([fn() for _ in range(reps)])


# ---------------------------------------------------------------------------- 1. plant step


def plant_pmsm_us(periods: int) -> float:
    from drive_hil.emulator.plant import pmsm
    from drive_hil.models.pmsm import PmsmParams

    step = pmsm.make_stepper(PmsmParams(), 1e-4, 2)
    x: pmsm.State = (0.0, 0.0, 0.0, 0.0)
    u = (20.0, 30.0, 0.5)
    t0 = time.process_time()
    for _ in range(periods):
        x = step(x, u)
    return (time.process_time() - t0) / periods * 1e6


def plant_srm_us(periods: int) -> float:
    """CPU time per 0.1 ms control period with 2 substeps."""
    from drive_hil.emulator.plant import srm

    stepper = srm.make_stepper(srm.SrmParams(), 1e-4, 2)
    x: srm.State = (10.0, 2.0, 0.0, 20.0, 0.3)
    u = (50.0, -20.0, 0.0, 5.0)
    t0 = time.process_time()
    for _ in range(periods):
        x = stepper(x, u)
    return (time.process_time() - t0) / periods * 1e6


def fmu_pmsm_us(periods: int) -> float | None:
    """The reference FMU (drive-hil's PMSM, FMI 2.0) through fmpy, as the FMU plant steps
    it: setReal, doStep and getReal per 0.1 ms period, 2 substeps; None without fmpy or a
    C compiler."""
    import tempfile

    try:
        import fmpy
        from fmpy.fmi2 import FMU2Slave

        from drive_hil.emulator.fmu import build
        with tempfile.TemporaryDirectory() as tmp:
            path = build.build(Path(tmp) / "pmsm.fmu")
            md = fmpy.read_model_description(str(path))
            unzipped = fmpy.extract(str(path), str(Path(tmp) / "x"))
            vr = {v.name: v.valueReference for v in md.modelVariables}
            f = FMU2Slave(guid=md.guid, unzipDirectory=unzipped,
                          modelIdentifier=md.coSimulation.modelIdentifier, instanceName="b")
            f.instantiate()
            f.setupExperiment(startTime=0.0)
            f.enterInitializationMode()
            f.exitInitializationMode()
            ins = [vr[n] for n in ("u_a", "u_b", "u_c", "t_load")]
            outs = [vr[n] for n in ("theta_m", "omega_m", "i_a", "i_b", "i_c")]
            t0 = time.process_time()
            for k in range(periods):
                f.setReal(ins, [20.0, -10.0, -10.0, 0.5])
                f.doStep(currentCommunicationPoint=k * 1e-4, communicationStepSize=1e-4)
                f.getReal(outs)
            spent = (time.process_time() - t0) / periods * 1e6
            f.terminate()
            f.freeInstance()
            return spent
    except Exception:  # no fmpy, no compiler: the row says n/a
        return None


def srm_law_us(law: str, periods: int) -> float:
    """CPU per control period of the SRM controller's law stage (no bus): ``known`` or an
    adaptive update law, closed around the plant on the trapezoid, the plant not counted."""
    import math

    from drive_hil.config import ReferenceConfig
    from drive_hil.controller.laws.srm import SrmControl, SrmGains
    from drive_hil.controller.laws.srm_adaptive import AdaptiveGains, SrmAdaptive
    from drive_hil.emulator.plant import srm
    from drive_hil.models.srm import SrmModel
    from drive_hil.references import SpeedReference

    p = srm.SrmParams()
    m = SrmModel.of(p).perturbed(0.2)  # the sweeps' controller.model_error
    dt = 1e-4
    ctrl: SrmControl | SrmAdaptive
    if law == "known":
        ctrl = SrmControl(m, SrmGains(2000.0, 40.0, 40.0, 60.0), "balanced", 60.0, 200.0, dt)
    else:
        ctrl = SrmAdaptive(m, law, AdaptiveGains(gamma=1e5, k_e0=2e4, i_max=60.0), "balanced",
                           60.0, 200.0, dt)
    ref = SpeedReference(ReferenceConfig(kind="trapezoid", speed_rpm=300.0, start_s=0.05,
                                         ramp_s=0.3, hold_s=0.3))
    step = srm.make_stepper(p, dt, 2)
    x: srm.State = (0.0, 0.0, 0.0, 0.0, 0.0)
    spent = 0
    for k in range(periods):
        t0 = time.perf_counter_ns()
        u = ctrl.update(x[4], x[3], (x[0], x[1], x[2]), ref((k % 10_000) * dt))
        spent += time.perf_counter_ns() - t0
        u = tuple(max(-200.0, min(200.0, v)) for v in u)
        x = step(x, (u[0], u[1], u[2], 5.0))
        if not all(math.isfinite(v) for v in x):
            raise RuntimeError("the SRM law benchmark diverged")
    return spent / periods / 1e3


def gem_pmsm_us(periods: int) -> float | None:
    """gym-electric-motor's PMSM environment step at the same period and parameters."""
    try:
        import warnings

        import numpy as np

        warnings.filterwarnings("ignore")
        import gym_electric_motor as gem
    except ImportError:
        return None
    from drive_hil.emulator.plant.pmsm import PmsmParams

    p = PmsmParams()
    env = gem.make("Cont-CC-PMSM-v0", tau=1e-4, visualization=(),
                   motor=dict(motor_parameter=dict(p=p.n_p, r_s=p.r_s, l_d=p.l_d, l_q=p.l_q,
                                                   psi_p=p.psi_m, j_rotor=p.j)))
    env.reset(seed=0)
    a = np.array([0.05, -0.02, -0.03])
    for _ in range(100):
        env.step(a)
    t0 = time.process_time()
    for _ in range(periods):
        out = env.step(a)
        if out[2] or out[3]:
            env.reset()
    return (time.process_time() - t0) / periods * 1e6


# ------------------------------------------------------------------ 2. lockstep against echo


RAW_GROUP, RAW_PORT = "239.74.163.9", 43290


def raw_echo_per_s(n: int) -> float:
    """The plain socket module's 1:1 echo between two processes (no python-can)."""
    server = subprocess.Popen([sys.executable, "-m", "bench.echo", "raw-server", RAW_GROUP,
                               str(RAW_PORT)], cwd=ROOT)
    try:
        out = subprocess.run([sys.executable, "-m", "bench.echo", "raw-client", RAW_GROUP,
                              str(RAW_PORT), str(n)], cwd=ROOT, capture_output=True, text=True,
                             timeout=300, check=True)
    finally:
        server.wait(timeout=30)
    return float(json.loads(out.stdout)["per_s"])


def c_program(name: str) -> tuple[Path | None, str | None]:
    """bench/c/NAME.c built with the system compiler into a temporary folder, or the reason
    there is none."""
    import shutil

    cc = shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
    if cc is None:
        return None, "no C compiler (cc, gcc, clang) on PATH"
    exe = Path(tempfile.gettempdir()) / f"drive-hil-bench-{name}"
    r = subprocess.run([cc, "-O2", "-o", str(exe), str(ROOT / "bench" / "c" / f"{name}.c")],
                       capture_output=True, text=True, timeout=120)
    if r.returncode != 0:
        return None, f"{cc} failed: {r.stderr.strip()[-300:]}"
    return exe, None


def c_echo_per_s(n: int) -> float | None:
    exe, _ = c_program("echo")
    if exe is None:
        return None
    port = str(RAW_PORT + 1)
    server = subprocess.Popen([str(exe), "server", RAW_GROUP, port])
    try:
        out = subprocess.run([str(exe), "client", RAW_GROUP, port, str(n)], capture_output=True,
                             text=True, timeout=300, check=True)
    finally:
        server.wait(timeout=30)
    return float(json.loads(out.stdout)["per_s"])


def c_tick_floor(hz: int, seconds: float) -> dict[str, Any] | None:
    exe, _ = c_program("tick")
    if exe is None:
        return None
    out = subprocess.run([str(exe), str(hz), str(seconds)], capture_output=True, text=True,
                         timeout=600, check=True)
    return dict(json.loads(out.stdout))


def echo_per_s(spec: str, n: int, frames_out: int = 1) -> float:
    server = subprocess.Popen([sys.executable, "-m", "bench.echo", "server", spec], cwd=ROOT)
    try:
        out = subprocess.run([sys.executable, "-m", "bench.echo", "client", spec, str(n),
                              str(frames_out)],
                             cwd=ROOT, capture_output=True, text=True, timeout=300, check=True)
    finally:
        server.wait(timeout=30)
    return float(json.loads(out.stdout)["per_s"])


def lockstep(spec: str, duration_s: float, extra: list[str] | None = None) -> dict[str, Any]:
    """One two-process lockstep run of the seed scenario; cycles per second of the loop
    (emulator's wall time, process start-up excluded)."""
    from drive_hil.runner import run_scenario
    from drive_hil.scenario import load_scenario
    from drive_hil.wire.bus import parse_spec

    sets = [f"run.duration_s={duration_s}", *(extra or [])]
    sc = load_scenario(ROOT / "scenarios" / "pmsm_seed.toml", sets)
    with tempfile.TemporaryDirectory() as d:
        rep = run_scenario(sc, parse_spec(spec), Path(d), sets, lan=False, plots=False,
                           progress=False, wall_timeout_s=600)
    emu = rep["emulator"]
    cycles = max(1, emu["cycles"])
    return {"cycles_per_s": emu["cycles"] / emu["wall_time_s"], "passed": rep["passed"],
            "latency_us": rep["latency_us"],
            "cpu_per_sim_s": (emu["cpu_s"] + rep["controller"]["cpu_s"]) / rep["sim_time_s"],
            "frames_per_node_per_cycle": (emu["frames"]["rx"] + emu["link"].get("own_echoes", 0))
            / cycles, "peak_rss_mib": emu.get("peak_rss_mib")}


def spawn_to_first_frame(spec: str) -> dict[str, float]:
    """Seconds from spawning a node process to its first frame on the bus: the emulator's
    (its INIT status and offers of sample 0), then, with the emulator offering, the
    controller's first VoltageCommand. Start-up is what every test, sweep run and CI job
    pays twice per run."""
    import can

    from drive_hil.wire.bus import parse_spec
    from drive_hil.wire.protocol import Protocol

    bus_spec = parse_spec(spec)
    command_id = Protocol(0).command.frame_id
    listener = can.Bus(interface="udp_multicast", channel=bus_spec.channel)

    def first(ids: Callable[[int], bool], deadline: float) -> float | None:
        while time.perf_counter() < deadline:
            m = listener.recv(timeout=0.05)
            if m is not None and ids(m.arbitration_id):
                return time.perf_counter()
        return None

    def node(role: str, out: str) -> subprocess.Popen[bytes]:
        return subprocess.Popen(
            [sys.executable, "-P", "-m", "drive_hil.cli", role, "scenarios/pmsm_seed.toml",
             "--bus", spec, "--out", out, "--set", "run.duration_s=0.05"],
            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

    try:
        with tempfile.TemporaryDirectory() as d:
            t0 = time.perf_counter()
            emu = node("emulator", d)
            t_emu = first(lambda i: i != command_id, t0 + 30)
            t1 = time.perf_counter()
            ctrl = node("controller", d)
            t_ctrl = first(lambda i: i == command_id, t1 + 30)
            for proc in (emu, ctrl):
                try:
                    proc.wait(timeout=60)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
    finally:
        listener.shutdown()
    return {"emulator_s": (t_emu - t0) if t_emu else float("nan"),
            "controller_s": (t_ctrl - t1) if t_ctrl else float("nan")}


def startup_section(reps: int) -> dict[str, Any]:
    runs = [spawn_to_first_frame(GROUP) for _ in range(reps)]
    return {"startup": {role: stats([r[f"{role}_s"] for r in runs])
                        for role in ("emulator", "controller")}}


def axes_run(spec: str, n_axes: int, duration_s: float,
             extra: list[str] | None = None) -> dict[str, float]:
    """n_axes emulator/controller pairs on one bus, each pair on its own node id."""
    procs = []
    with tempfile.TemporaryDirectory() as d:
        for axis in range(n_axes):
            out = Path(d) / f"a{axis}"
            common = ["scenarios/pmsm_seed.toml", "--bus", spec, "--out", str(out), "--set",
                      f"run.axis={axis}", "--set", f"run.duration_s={duration_s}"]
            for s in extra or []:
                common += ["--set", s]
            procs.append(subprocess.Popen([sys.executable, "-m", "drive_hil.cli", "controller",
                                           *common], cwd=ROOT))
            procs.append(subprocess.Popen([sys.executable, "-m", "drive_hil.cli", "emulator",
                                           *common], cwd=ROOT))
        try:
            for p in procs:
                p.wait(timeout=900)
        except subprocess.TimeoutExpired:
            for p in procs:
                p.kill()
            raise SystemExit(f"bench: {n_axes} axes on {spec} did not finish in 900 s") from None
        rates, cpu, frames, seen, cycles, delivered = [], 0.0, 0, 0, 0, 0
        for axis in range(n_axes):
            paths = [Path(d) / f"a{axis}" / f"{role}.json" for role in ("emulator", "controller")]
            missing = [p.name for p in paths if not p.exists()]
            if missing:
                raise SystemExit(f"bench: axis {axis} of {n_axes} on {spec}: no "
                                 f"{', '.join(missing)} (the node failed; its error is above)")
            emu, ctrl = (json.loads(p.read_text()) for p in paths)
            rates.append(emu["cycles"] / emu["wall_time_s"])
            cpu += emu["cpu_s"] + ctrl["cpu_s"]  # the nodes' own loops, start-up excluded
            frames += emu["frames"]["tx"] + emu["frames"]["rx"]
            seen += emu["frames"]["rx"] + ctrl["frames"]["rx"]  # reached Python, own aside
            # what each node's socket took in: frames for it, and its own looped back
            delivered += (emu["frames"]["rx"] + ctrl["frames"]["rx"]
                          + emu.get("link", {}).get("own_echoes", 0)
                          + ctrl.get("link", {}).get("own_echoes", 0))
            cycles += emu["cycles"]
    sim = duration_s * n_axes
    # bits on a 1 Mbit/s bus at the loop's own rate: 3 frames of ~125 bits per cycle per axis
    bus_load = sum(rates) * 3 * 125 / 1e6
    return {"cycles_per_s_per_axis": statistics.median(rates),
            "cpu_s_per_axis_s": cpu / sim, "bus_load": bus_load, "frames": frames,
            "frames_in_per_node_cycle": seen / (2 * cycles) if cycles else None,
            "frames_per_node_per_cycle": delivered / (2 * cycles) if cycles else None}


def axes_only(spec: str, duration_s: float) -> dict[str, Any]:
    """Section 4 alone on any bus, with and without ``run.receive_filters`` (``--axes-only``;
    for socketcan inside the VM, where only the frame counts mean something, not the times)."""
    res: dict[str, Any] = {"machine": machine(), "bus": spec, "duration_s": duration_s}
    for label, extra in (("unfiltered", []), ("receive_filters", ["run.receive_filters=true"])):
        res[label] = {str(n): axes_run(spec, n, duration_s, extra) for n in (1, 2, 4, 8)}
    return res


def axes_table(res: dict[str, Any]) -> str:
    lines = [f"Axes on {res['bus']} ({res['machine']['date']}), {res['duration_s']} s each:",
             "",
             "| axes | frames reaching a node per cycle: unfiltered / receive_filters | "
             "CPU s per simulated axis-s: unfiltered / receive_filters |",
             "|---|---|---|"]
    for n in ("1", "2", "4", "8"):
        u, f = res["unfiltered"][n], res["receive_filters"][n]
        lines.append(f"| {n} | {u['frames_in_per_node_cycle']:.2f} / "
                     f"{f['frames_in_per_node_cycle']:.2f} | {u['cpu_s_per_axis_s']:.2f} / "
                     f"{f['cpu_s_per_axis_s']:.2f} |")
    return "\n".join(lines)


# --------------------------------------------------------------------------------- report


def machine() -> dict[str, Any]:
    libs = {}
    for name in ("python-can", "cantools", "numpy", "autosar-e2e", "gym-electric-motor"):
        try:
            libs[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            libs[name] = None
    return {"cores": os.cpu_count(), "python": platform.python_version(),
            "platform": platform.platform(), "libraries": libs,
            "date": time.strftime("%Y-%m-%d %H:%M:%S")}


def run_all(quick: bool, loaded: bool = False, realtime_only: bool = False) -> dict[str, Any]:
    if realtime_only:
        res: dict[str, Any] = {"quick": quick, "machine": machine(), **realtime_section(quick)}
        if loaded:
            res["loaded"] = realtime_section(quick, burners=2)
        return res
    reps = 3 if quick else 5
    periods = 20_000 if quick else 100_000
    gem_periods = 2_000 if quick else 10_000
    res = {"quick": quick, "machine": machine()}

    pm = repeat(lambda: plant_pmsm_us(periods), reps)
    srm_s = repeat(lambda: plant_srm_us(periods // 2) or 0.0, reps)
    srm_v = srm_s["median"]
    gem_v = gem_pmsm_us(gem_periods)
    gem_s = repeat(lambda: gem_pmsm_us(gem_periods) or 0.0, reps) if gem_v else None
    fmu_s = (repeat(lambda: fmu_pmsm_us(periods // 10) or 0.0, reps)
             if fmu_pmsm_us(100) is not None else None)
    res["plant_us_per_period"] = {"pmsm": pm["median"], "srm": srm_v,
                                  "gem_pmsm": gem_s["median"] if gem_s else None,
                                  "fmu_pmsm": fmu_s["median"] if fmu_s else None}
    res["plant_detail"] = {"pmsm": pm, "gem_pmsm": gem_s}
    res["plant_speedup_vs_gem"] = gem_s["median"] / pm["median"] if gem_s else None
    law_periods = 3_000 if quick else 10_000
    res["srm_law_us_per_period"] = {
        law: repeat(lambda law=law: srm_law_us(law, law_periods), reps)["median"]
        for law in ("known", "least_squares", "lyapunov")}

    dur = 0.2 if quick else 1.0
    n_echo = int(dur / 1e-4)
    echo, echo2, lock, lock_bp, lat, raw, c_echo, cpu, cpu_bp = ([] for _ in range(9))
    for _ in range(reps):  # alternate, so drift hits all alike
        echo.append(echo_per_s(GROUP, n_echo))
        echo2.append(echo_per_s(GROUP, n_echo, frames_out=2))
        raw.append(raw_echo_per_s(n_echo))
        ce = c_echo_per_s(n_echo)
        if ce is not None:
            c_echo.append(ce)
        r = lockstep(GROUP, dur)
        lock.append(r["cycles_per_s"])
        lat.append(r["latency_us"]["p50"])
        cpu.append(r["cpu_per_sim_s"])
        r = lockstep(GROUP, dur, [f"run.busy_poll_us={BUSY_POLL_US}"])
        lock_bp.append(r["cycles_per_s"])
        cpu_bp.append(r["cpu_per_sim_s"])
    res["echo_cycles_per_s"] = statistics.median(echo)
    res["raw_echo_cycles_per_s"] = statistics.median(raw)
    res["c_echo_cycles_per_s"] = statistics.median(c_echo) if c_echo else None
    res["c_echo_skipped"] = None if c_echo else c_program("echo")[1]
    res["lockstep_cycles_per_s"] = statistics.median(lock)
    res["lockstep_vs_echo"] = statistics.median([a / b for a, b in zip(lock, echo, strict=True)])
    res["lockstep_busy_poll_cycles_per_s"] = statistics.median(lock_bp)
    res["lockstep_busy_poll_vs_echo"] = statistics.median(
        [a / b for a, b in zip(lock_bp, echo, strict=True)])
    res["lockstep_cpu_per_sim_s"] = statistics.median(cpu)
    res["lockstep_busy_poll_cpu_per_sim_s"] = statistics.median(cpu_bp)
    res["echo_2to1_cycles_per_s"] = statistics.median(echo2)
    res["lockstep_vs_echo_2to1"] = statistics.median(
        [a / b for a, b in zip(lock, echo2, strict=True)])
    res["rtf_at_0p1ms"] = res["lockstep_cycles_per_s"] * 1e-4
    res["rtf_at_0p1ms_busy_poll"] = res["lockstep_busy_poll_cycles_per_s"] * 1e-4
    res["loop_detail"] = {"bus": GROUP, "echo": stats(echo), "echo_2to1": stats(echo2),
                          "raw_echo": stats(raw), "c_echo": stats(c_echo) if c_echo else None,
                          "lockstep": stats(lock), "lockstep_busy_poll": stats(lock_bp),
                          "busy_poll_us": BUSY_POLL_US,
                          "lockstep_latency_p50_us": stats(lat)}
    # emulator memory: a short and a long lockstep run (60 s; --quick: 10 s)
    long_s = 10.0 if quick else 60.0
    res["emulator_rss_mib"] = {
        "1s": lockstep(GROUP, 1.0)["peak_rss_mib"],
        "60s": lockstep(GROUP, long_s, [f"run.busy_poll_us={BUSY_POLL_US}"])["peak_rss_mib"],
        "long_run_s": long_s}

    res.update(startup_section(reps))

    res["axes"] = {}
    for n in (1, 2, 4, 8):
        res["axes"][str(n)] = axes_run(GROUP, n, 0.05 if quick else 0.2)

    res.update(realtime_section(quick))
    if loaded:
        res["loaded"] = realtime_section(quick, burners=2)
    n_frames = 200_000 if quick else 1_000_000
    an, rd = [], []
    with tempfile.TemporaryDirectory() as d:
        log = Path(d) / "big.blf"
        write_synthetic_log(log, n_frames)
        for _ in range(reps):
            rd.append(reader_frames_per_s(log))
            an.append(analyze_frames_per_s(log))
    res["analyze_frames_per_s"] = statistics.median(an)
    res["reader_frames_per_s"] = statistics.median(rd)
    res["analyze_detail"] = {"frames": n_frames, "analyze": stats(an), "reader": stats(rd)}
    return res


# ------------------------------------------------------------------------- 3. real time

REALTIME_RATES = (2000, 5000, 10000, 20000)
IO_GROUP, IO_PORT = "239.74.163.10", 43150


def c_io_floor(hz: int, seconds: float) -> dict[str, Any] | None:
    """bench/c/rtio.c: the emulator's I/O each tick in C against a partner (the I/O floor)."""
    exe, _ = c_program("rtio")
    if exe is None:
        return None
    out = subprocess.run([str(exe), str(hz), str(seconds), IO_GROUP, str(IO_PORT)],
                         capture_output=True, text=True, timeout=600, check=True)
    return dict(json.loads(out.stdout))


def realtime_section(quick: bool, burners: int = 0) -> dict[str, Any]:
    """Section 3 at each rate, in this launch: the bare C tick loop and the C I/O loop (the
    floors), then the real-time scenario; ``burners`` CPU burners beside it (``--loaded``).
    The target: the emulator late on at most 2x the I/O floor + 0.2 % of its ticks."""
    rt_dur = 2.0 if quick else 10.0
    procs = [subprocess.Popen([sys.executable, "-c", "while 1: pass"]) for _ in range(burners)]
    out: dict[str, Any] = {"realtime": {}, "realtime_floor": {}, "realtime_io_floor": {},
                           "overruns": {}, "burners": burners}
    try:
        for hz in REALTIME_RATES:
            key = str(hz)
            floor = c_tick_floor(hz, rt_dur)
            io = c_io_floor(hz, rt_dur)
            r = realtime_run(GROUP, hz, rt_dur)
            r["floor"], r["io_floor"] = floor, io
            io_rate = io["miss_rate"] if io else None
            r["target_late_tick_rate"] = None if io_rate is None else 2 * io_rate + 0.002
            r["meets_target"] = (None if io_rate is None
                                 else r["late_tick_rate"] <= r["target_late_tick_rate"])
            out["realtime"][key] = r
            out["realtime_floor"][key] = floor["miss_rate"] if floor else None
            out["realtime_io_floor"][key] = io_rate
            out["overruns"][key] = r["overrun_periods"]
            out["engine"] = r["engine"]
    finally:
        for p in procs:
            p.kill()
            p.wait()
    out["realtime_floor_skipped"] = (None if out["realtime_floor"][str(REALTIME_RATES[0])]
                                     is not None else c_program("tick")[1])
    # a rate is clean when neither side missed: no late command and no late tick of the rig
    clean = [int(hz) for hz, r in out["realtime"].items()
             if r["deadline_misses"] == 0 and r["emulator_late_ticks"] == 0]
    out["realtime_max_hz_without_miss"] = max(clean) if clean else None
    return out



def realtime_run(spec: str, hz: int, duration_s: float) -> dict[str, Any]:
    """The real-time scenario at ``hz`` for ``duration_s``: timing figures only (the control
    gains are the scenario's; what counts here is whether the loop keeps its deadlines)."""
    from drive_hil.runner import run_scenario
    from drive_hil.scenario import load_scenario
    from drive_hil.wire.bus import parse_spec

    sets = [f"run.control_period_s={1.0 / hz}", f"run.duration_s={duration_s}",
            "criteria.safe_state_allowed=true", "plant.max_current_a=65"]
    sc = load_scenario(ROOT / "scenarios" / "pmsm_realtime.toml", sets)
    with tempfile.TemporaryDirectory() as d:
        rep = run_scenario(sc, parse_spec(spec), Path(d), sets, lan=False, plots=False,
                           progress=False, wall_timeout_s=600)
    emu = rep["emulator"]
    return {"miss_rate": rep["miss_rate"], "deadline_misses": rep["deadline_misses"],
            "engine": {"emulator": emu["engine"], "controller": rep["controller"]["engine"]},
            "overrun_periods": emu["overrun"]["periods"], "ended_by": rep["ended_by"],
            "latency_p50_us": rep["latency_us"]["p50"],
            "latency_p99_us": rep["latency_us"]["p99"],
            "latency_max_us": rep["latency_us"]["max"],
            "jitter_p99_us": rep["tick_jitter_us"]["p99"],
            "jitter_max_us": rep["tick_jitter_us"]["max"],
            "tick_misses": rep["tick_misses"], "cycles": rep["cycles"],
            "emulator_late_ticks": rep["emulator_late_ticks"],
            "late_tick_rate": rep["emulator_late_ticks"] / max(1, rep["cycles"]),
            "controller_late_commands": rep["controller_late_commands"]}


# ------------------------------------------------------------------------- 5. analysis


def write_synthetic_log(path: Path, n_frames: int) -> None:
    """A lockstep-like log: encoder, currents and command frames of one axis at 10 kHz."""
    import can

    from drive_hil.wire.protocol import Protocol

    p = Protocol(0)
    t0 = 1.7e9
    with can.Logger(str(path)) as log:
        for k in range(n_frames // 3):
            t = t0 + k * 1e-4
            for dt, codec, vals in ((0.0, p.encoder, (k % 4096, 1.0, 2.0, 0)),
                                    (2e-5, p.currents, (k % 16, 0.5, -0.25, -0.25)),
                                    (7e-5, p.command, (k % 4096, 10.0, -5.0, -5.0, 1))):
                log.on_message_received(can.Message(
                    timestamp=t + dt, arbitration_id=codec.frame_id,
                    data=codec.pack(k % 15, *vals), is_extended_id=False))


def reader_frames_per_s(path: Path) -> float:
    """A plain loop over python-can's log reader: the floor any Python analysis pays."""
    import can

    t0 = time.perf_counter()
    n = sum(1 for _ in can.LogReader(str(path)))
    return n / (time.perf_counter() - t0)


def analyze_frames_per_s(path: Path) -> float:
    from drive_hil.analysis.analyze import analyze
    from drive_hil.analysis.logs import read_log
    from drive_hil.wire.protocol import load_database

    t0 = time.perf_counter()
    fr = read_log(path)
    analyze(fr, load_database(), 1_000_000, cycle_override_s=1e-4)
    return len(fr) / (time.perf_counter() - t0)


def _fmt(v: Any, spec: str = ".3g") -> str:
    return "n/a" if v is None else format(v, spec)


def tables(res: dict[str, Any]) -> str:
    m = res["machine"]
    pu = res["plant_us_per_period"]
    lines = [
        f"Measured {m['date']} on {m['cores']} cores, Python {m['python']}, python-can "
        f"{m['libraries']['python-can']}, cantools {m['libraries']['cantools']}"
        + (" (`--quick`)" if res["quick"] else "") + ". Medians of "
        f"{res['plant_detail']['pmsm']['n']} repetitions.",
        "",
        "| plant step, CPU per 0.1 ms period | us |",
        "|---|---|",
        f"| drive-hil PMSM (RK4, 2 substeps) | {_fmt(pu['pmsm'])} |",
        f"| drive-hil SRM (RK4, 2 substeps, diode clamp) | {_fmt(pu['srm'])} |",
        f"| gym-electric-motor Cont-CC-PMSM-v0 step | {_fmt(pu['gem_pmsm'])} |",
        f"| drive-hil PMSM as an FMU through fmpy (docs/fmu.md) | "
        f"{_fmt(pu.get('fmu_pmsm'))} |",
        f"| **speed-up against gym-electric-motor** | **{_fmt(res['plant_speedup_vs_gem'])}x** |",
        "",
        "| SRM controller law stage, wall time per 0.1 ms period (no bus) | us |",
        "|---|---|",
        *(f"| {law} | {_fmt(v)} |" for law, v in res.get("srm_law_us_per_period", {}).items()),
        "",
        f"| loop over {res['loop_detail']['bus']} (private namespace) | cycles/s |",
        "|---|---|",
        f"| C echo, two processes (floor) | {_fmt(res.get('c_echo_cycles_per_s'), '.0f')} |"
        + (f" skipped: {res['c_echo_skipped']}" if res.get("c_echo_skipped") else ""),
        f"| plain `socket`-module echo, two processes | "
        f"{_fmt(res.get('raw_echo_cycles_per_s'), '.0f')} |",
        f"| bare python-can echo, two processes | {_fmt(res['echo_cycles_per_s'], '.0f')} |",
        f"| drive-hil lockstep, seed scenario (default: busy-poll 50 us) | "
        f"{_fmt(res['lockstep_cycles_per_s'], '.0f')} |",
        f"| **lockstep / python-can echo** | **{_fmt(res['lockstep_vs_echo'], '.2f')}** |",
        f"| drive-hil lockstep, run.busy_poll_us = "
        f"{_fmt(res['loop_detail'].get('busy_poll_us'), '.0f')} (blocking receive) | "
        f"{_fmt(res.get('lockstep_busy_poll_cycles_per_s'), '.0f')} |",
        f"| **lockstep blocking / python-can echo** | "
        f"**{_fmt(res.get('lockstep_busy_poll_vs_echo'), '.2f')}** |",
        f"| echo with the protocol's frame count (2 out, 1 back) | "
        f"{_fmt(res['echo_2to1_cycles_per_s'], '.0f')} |",
        f"| lockstep / 2:1 echo | {_fmt(res['lockstep_vs_echo_2to1'], '.2f')} |",
        f"| real-time factor at 0.1 ms (default / blocking) | "
        f"{_fmt(res['rtf_at_0p1ms'], '.2f')} / {_fmt(res.get('rtf_at_0p1ms_busy_poll'), '.2f')} |",
        f"| CPU s of both nodes per simulated s (default / blocking) | "
        f"{_fmt(res.get('lockstep_cpu_per_sim_s'), '.2f')} / "
        f"{_fmt(res.get('lockstep_busy_poll_cpu_per_sim_s'), '.2f')} |",
        "",
        "| emulator peak RSS, lockstep | MiB |",
        "|---|---|",
        f"| 1 s | {_fmt((res.get('emulator_rss_mib') or {}).get('1s'))} |",
        f"| {_fmt((res.get('emulator_rss_mib') or {}).get('long_run_s'))} s | "
        f"{_fmt((res.get('emulator_rss_mib') or {}).get('60s'))} |",
        "",
        "| axes on one bus | cycles/s per axis | CPU s per simulated axis-s | 1 Mbit/s bus load "
        "| frames per node per cycle |",
        "|---|---|---|---|---|",
    ]
    for n, a in res["axes"].items():
        lines.append(f"| {n} | {a['cycles_per_s_per_axis']:.0f} | {a['cpu_s_per_axis_s']:.2f} "
                     f"| {a['bus_load']:.2f} | {_fmt(a.get('frames_per_node_per_cycle'))} |")
    lines += realtime_table(res, "")
    if res.get("loaded"):
        lines += realtime_table(res["loaded"], f" beside {res['loaded']['burners']} CPU burners")
    if res.get("startup"):
        lines += ["", startup_table(res)]
    ad = res.get("analyze_detail")
    if ad:
        lines += [
            "",
            f"| analysis of a {ad['frames']:,}-frame BLF log | frames/s |",
            "|---|---|",
            f"| plain loop over python-can's `LogReader` | {res['reader_frames_per_s']:,.0f} |",
            f"| `drive-hil analyze` (read, vectorized analysis, exact bus load) | "
            f"{res['analyze_frames_per_s']:,.0f} |",
            f"| **analyze / reader** | "
            f"**{res['analyze_frames_per_s'] / res['reader_frames_per_s']:.2f}** |",
        ]
    return "\n".join(lines) + "\n"


def startup_table(res: dict[str, Any]) -> str:
    st = res["startup"]
    return "\n".join([
        "| spawn to first frame on the bus | median s | min | max |",
        "|---|---|---|---|",
        *(f"| {role} | {_fmt(st[role]['median'])} | {_fmt(st[role]['min'])} | "
          f"{_fmt(st[role]['max'])} |" for role in ("emulator", "controller")),
    ])


def realtime_table(res: dict[str, Any], title: str) -> list[str]:
    rt = res.get("realtime")
    if not rt:
        return []
    eng = res.get("engine") or {}
    emu_e, ctl_e = eng.get("emulator", {}), eng.get("controller", {})
    lines = [
        "",
        f"Real time{title}: the emulator on the {emu_e.get('name')} engine "
        f"({emu_e.get('sched')}), drive-hil's controller on the {ctl_e.get('name')} frame "
        "path. Late: a tick woken more than one period after its deadline. Target: the "
        "emulator late on at most 2x the C I/O floor + 0.2 % of its ticks.",
        "",
        f"| real time{title}, udp_multicast | emulator late ticks | C I/O floor, late "
        "| bare C tick loop, late | target | rig overrun periods | commands late or "
        "missing | latency p50 / p99 / max [us] |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for hz, r in rt.items():
        ok = r.get("meets_target")
        lines.append(
            f"| {int(hz) / 1000:g} kHz, {r['cycles']} cycles | "
            f"{_fmt(r.get('late_tick_rate'), '.4f')} | "
            f"{_fmt((res.get('realtime_io_floor') or {}).get(hz), '.4f')} | "
            f"{_fmt((res.get('realtime_floor') or {}).get(hz), '.4f')} | "
            f"{_fmt(r.get('target_late_tick_rate'), '.4f')} "
            f"{'met' if ok else 'missed' if ok is not None else ''} | "
            f"{_fmt(r.get('overrun_periods'))} | {r['miss_rate']:.4f} | "
            f"{_fmt(r['latency_p50_us'], '.0f')} / {_fmt(r['latency_p99_us'], '.0f')} / "
            f"{_fmt(r['latency_max_us'], '.0f')} |")
    lines.append("| highest rate without a miss (the rig's late ticks count) | "
                 f"{_fmt(res.get('realtime_max_hz_without_miss'))} Hz | | | | | | |")
    return lines


def write_doc(res: dict[str, Any]) -> None:
    start, end = "<!-- bench:start -->", "<!-- bench:end -->"
    text = DOC.read_text() if DOC.exists() else f"# Performance\n\n{start}\n{end}\n"
    if start not in text:
        text += f"\n{start}\n{end}\n"
    head, rest = text.split(start, 1)
    _, tail = rest.split(end, 1)
    DOC.write_text(f"{head}{start}\n{tables(res)}{end}{tail}")


def main() -> int:
    ap = argparse.ArgumentParser(prog="python -m bench", description=__doc__)
    ap.add_argument("--quick", action="store_true", help="a short run (under two minutes)")
    ap.add_argument("--name", default="latest", help="results file name (default latest)")
    ap.add_argument("--no-doc", action="store_true", help="do not update docs/performance.md")
    ap.add_argument("--axes-only", metavar="SPEC",
                    help="only section 4 on this bus, with and without run.receive_filters "
                         "(writes results/axes_<interface>.json)")
    ap.add_argument("--axes-duration", type=float, default=0.05, metavar="S")
    ap.add_argument("--loaded", action="store_true",
                    help="also section 3 beside two CPU burners (python -c 'while 1: pass')")
    ap.add_argument("--realtime-only", action="store_true",
                    help="only section 3 (with --loaded: both tables)")
    ap.add_argument("--startup-only", action="store_true",
                    help="only the time from spawning each node to its first frame")
    args = ap.parse_args()
    from drive_hil.errors import BusSpecError, LeakRefused
    from drive_hil.wire.bus import check_multicast_confined, parse_spec

    axes_spec = None
    if args.axes_only:
        try:
            axes_spec = parse_spec(args.axes_only)
        except BusSpecError as exc:
            ap.error(str(exc))
        if axes_spec.interface == "virtual":
            ap.error("--axes-only starts processes: the virtual interface connects buses "
                     "inside one process only (use udp_multicast or socketcan)")
        if not args.axes_duration > 0:
            ap.error("--axes-duration must be > 0")
    if axes_spec is None or axes_spec.is_multicast:
        group = axes_spec.channel if axes_spec is not None else GROUP.split(":", 1)[1]
        try:
            check_multicast_confined(group)
        except LeakRefused:
            from drive_hil.host import netns

            netns.probe()
            env = {**os.environ, netns.ENV_MARK: "1"}
            cmd = [*netns.unshare_argv(), sys.executable, "-m", "bench", *sys.argv[1:]]
            return subprocess.call(cmd, env=env, cwd=ROOT)
    if axes_spec is not None:
        res = axes_only(str(axes_spec), args.axes_duration)
        RESULTS.mkdir(parents=True, exist_ok=True)
        (RESULTS / f"axes_{axes_spec.interface}.json").write_text(json.dumps(res, indent=2) + "\n")
        print(axes_table(res))
        return 0
    if args.startup_only:
        res = {"machine": machine(), **startup_section(5)}
        print(startup_table(res))
        return 0
    res = run_all(args.quick, loaded=args.loaded, realtime_only=args.realtime_only)
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / f"{args.name}.json").write_text(json.dumps(res, indent=2) + "\n")
    if args.realtime_only:
        lines = realtime_table(res, "")
        if res.get("loaded"):
            lines += realtime_table(res["loaded"], " beside 2 CPU burners")
        print("\n".join(lines))
        return 0
    if not args.no_doc:
        write_doc(res)
    print(tables(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
