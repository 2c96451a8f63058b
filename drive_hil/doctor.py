"""``drive-hil doctor``: what real time this host holds, measured (after rt-tests' cyclictest).

For each control rate it measures for a moment:

- the **timer floor**: a bare absolute-deadline sleep loop, in C (the compiled engine's
  ``timer_floor``) and in Python, on the normal scheduler and, where the host permits it, at
  SCHED_FIFO (the rig's priority, ``run.rig_priority``);
- the **I/O floor** on udp_multicast: the emulator's I/O each tick in C (drain the answers,
  send two sensor datagrams) against a partner process that answers (``io_floor``, the
  measurement of ``../shared/tools/rtio.c``).

A rate is *held* when the floor of the engine a real-time run would use (compiled where
built, at the rig's priority where permitted) is late on at most ``run.max_overrun_rate`` of
its ticks, on the timer and on the bus: the same rule that ends a run as ``rig_overrun``.
"""

from __future__ import annotations

import os
from typing import Any

from drive_hil.config import RunConfig
from drive_hil.emulator import engine

DEFAULT_RATES = (1000, 2000, 5000, 10000, 20000)
IO_GROUP, IO_PORT = "239.74.163.9", 43140


def fifo_permitted(priority: int) -> tuple[bool, str]:
    """Whether this process may run at SCHED_FIFO ``priority`` (tried and undone)."""
    try:
        old = os.sched_getscheduler(0), os.sched_getparam(0)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        os.sched_setscheduler(0, old[0], old[1])
        return True, ""
    except (OSError, AttributeError) as exc:
        return False, getattr(exc, "strerror", None) or str(exc)


def _python_floor(rate: float, seconds: float, fifo: bool, priority: int) -> dict[str, Any]:
    from drive_hil.timing import RigPriority

    with RigPriority(priority if fifo else None) as rig:
        n = max(1, round(rate * seconds))
        late, worst = engine._python_timer_floor(rate, n)
        on = rig.sched.startswith("fifo")
    return {"late": late, "ticks": n, "late_rate": late / n,
            "worst_late_us": round(worst * 1e-3, 1), "sched_fifo": on}


def _fmu_floor(path: str, rate: float, seconds: float, fifo: bool,
               priority: int) -> dict[str, Any]:
    """A Python absolute-deadline loop that steps an FMU plant (the default mapping, the
    PMSM's machine) once per tick, as the Python engine would: its late ticks."""
    from drive_hil.config import MotorConfig, PlantConfig, Scenario
    from drive_hil.emulator.adapters.fmu import FmuAdapter
    from drive_hil.models.fmu import FmuParams
    from drive_hil.timing import RigPriority

    sc = Scenario(run=RunConfig(mode="realtime", control_period_s=1.0 / rate),
                  motor=MotorConfig(kind="fmu", params=FmuParams(path=path)),
                  plant=PlantConfig(safe_state="short"))
    plant = FmuAdapter(sc)
    step, state = plant.stepper(), [plant.initial()]
    u = plant.full_input(plant.command(10.0, -5.0, -5.0)[0], 0.0)

    def tick() -> None:
        state[0] = step(state[0], u)

    n = max(1, round(rate * seconds))
    with RigPriority(priority if fifo else None):
        late_n, worst = engine._python_timer_floor(rate, n, tick)
    return {"ticks": n, "late": late_n, "late_rate": late_n / n,
            "worst_late_us": round(worst * 1e-3, 1)}


def measure(rates: tuple[int, ...] = DEFAULT_RATES, seconds: float = 1.0,
            io: bool = True, fmu: str | None = None) -> dict[str, Any]:
    """The floors at each rate and the rates held (see the module's docstring); with
    ``fmu``, also the floor of that FMU plant on the Python engine and the rates it holds."""
    run = RunConfig()
    priority = run.rig_priority or 10
    built, why = engine.compiled_status()
    fifo, fifo_why = fifo_permitted(priority)
    c = engine.compiled_module()
    floors: list[dict[str, Any]] = []
    scheds = (False, True) if fifo else (False,)
    for rate in rates:
        for on in scheds:
            floors += _floors_at(c, rate, seconds, on, priority, io)
    used_loop = "compiled" if built else "python"
    used_sched = f"fifo {priority}" if fifo else "other"
    limit = run.max_overrun_rate
    held = []
    for rate in rates:
        mine = [f for f in floors if f["rate_hz"] == rate and f["loop"] == used_loop
                and f["sched"] == used_sched]
        if mine and all(f["late_rate"] <= limit for f in mine):
            held.append(rate)
    fmu_held = None
    if fmu is not None:
        fmu_held = []
        for rate in rates:
            fl = _fmu_floor(fmu, float(rate), seconds, fifo, priority)
            floors.append({"rate_hz": rate, "kind": "fmu", "loop": "python",
                           "sched": used_sched, **fl})
            if fl["late_rate"] <= limit:
                fmu_held.append(rate)
    return {
        "fmu_rates_held_hz": fmu_held,
        "engine": {"compiled_built": built, "why_not": why, "real_time_runs_on": used_loop},
        "sched_fifo": {"permitted": fifo, "priority": priority, "why_not": fifo_why,
                       "real_time_runs_at": used_sched},
        "seconds_per_measurement": seconds,
        "max_overrun_rate": limit,
        "floors": floors,
        "rates_held_hz": held,
        "max_rate_held_hz": max(held) if held else None,
        "io_measured": bool(io and c is not None),
    }


def _floors_at(c: Any, rate: int, seconds: float, on: bool, priority: int,
               io: bool) -> list[dict[str, Any]]:
    """One rate and scheduler: the compiled timer and I/O floors (where built) and the Python
    timer floor."""
    sched = f"fifo {priority}" if on else "other"
    floors: list[dict[str, Any]] = []
    if c is not None:
        n = max(1, round(rate * seconds))
        late, worst, _ = c.timer_floor(float(rate), n, on)
        floors.append({"rate_hz": rate, "kind": "timer", "loop": "compiled", "sched": sched,
                       "ticks": n, "late": late, "late_rate": late / n,
                       "worst_late_us": round(worst * 1e-3, 1)})
        if io:
            late, worst, answers, _ = c.io_floor(IO_GROUP, IO_PORT, float(rate), n, on)
            floors.append({"rate_hz": rate, "kind": "io", "loop": "compiled", "sched": sched,
                           "ticks": n, "late": late, "late_rate": late / n, "answers": answers,
                           "worst_late_us": round(worst * 1e-3, 1)})
    py = _python_floor(float(rate), seconds, on, priority)
    floors.append({"rate_hz": rate, "kind": "timer", "loop": "python", "sched": sched,
                   **{k: py[k] for k in ("ticks", "late", "late_rate", "worst_late_us")}})
    return floors


def as_text(res: dict[str, Any]) -> str:
    e, f = res["engine"], res["sched_fifo"]
    lines = [
        f"engine: real time runs on the {e['real_time_runs_on']} engine"
        + ("" if e["compiled_built"] else f" ({e['why_not']})"),
        f"scheduler: {f['real_time_runs_at']}"
        + ("" if f["permitted"] else f" (SCHED_FIFO not permitted: {f['why_not']})"),
        f"late = a tick woken more than one period after its deadline; held: late on at most "
        f"{res['max_overrun_rate']:.2%} of {res['seconds_per_measurement']:g} s of ticks",
        "",
        f"{'rate':>8}  {'kind':<5} {'loop':<8} {'scheduler':<9} {'late':>8}  {'worst':>9}",
    ]
    for fl in res["floors"]:
        lines.append(f"{fl['rate_hz']:>6} Hz  {fl['kind']:<5} {fl['loop']:<8} "
                     f"{fl['sched']:<9} {fl['late_rate']:>8.3%}  {fl['worst_late_us']:>6.0f} us")
    held = res["rates_held_hz"]
    lines += ["", "this host holds: " + (", ".join(f"{r / 1000:g} kHz" for r in held)
                                         if held else "none of the rates measured")]
    fmu = res.get("fmu_rates_held_hz")
    if fmu is not None:
        lines.append("the FMU plant (Python engine) holds: "
                     + (", ".join(f"{r / 1000:g} kHz" for r in fmu) if fmu
                        else "none of the rates measured"))
    if not res["io_measured"]:
        lines.append("(the I/O floor needs the compiled engine and udp_multicast; the timer "
                     "floor alone was measured)")
    return "\n".join(lines) + "\n"
