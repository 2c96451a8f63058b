"""The two real-time engines (drive_hil/emulator/engine.py): the compiled one (C, optional)
is held to the Python one, and both own the rig's overruns.

- The compiled steppers against the Python fast steppers (to the bit) and against the
  reference RK4 over ``derivatives`` (1e-12), the SRM with currents reaching zero inside a step.
- The C codecs against the compiled Python codecs, every message of both DBCs.
- Both engines in lockstep, two processes: the same trace to 1e-12 and the same verdict.
- A forced overrun (the emulator stopped for 50 ms) ends as the rig's verdict, exit 3.
"""

from __future__ import annotations

import json
import math
import os
import random
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from drive_hil.emulator import engine
from drive_hil.emulator.plant import pmsm, srm
from drive_hil.host import netns
from drive_hil.models.pmsm import PmsmParams
from drive_hil.models.srm import SrmParams
from drive_hil.wire.fastlink import layout
from drive_hil.wire.protocol import Protocol

ROOT = Path(__file__).resolve().parent.parent
C = engine.compiled_module()
needs_compiled = pytest.mark.skipif(C is None, reason="the compiled engine is not built here "
                                    "(no C compiler at install time)")
needs_netns = pytest.mark.skipif(not netns.available(), reason="no private network namespace")


# ----------------------------------------------------------------------------- plant


@needs_compiled
def test_compiled_pmsm_step_is_the_python_step_to_the_bit() -> None:
    p = PmsmParams()
    rng = random.Random(1)
    params = engine.plant_params("pmsm", p)
    for dt, substeps in ((1e-4, 2), (5e-4, 4), (1e-3, 1)):
        fast = pmsm.make_stepper(p, dt, substeps)
        for _ in range(200):
            x = (rng.uniform(-30, 30), rng.uniform(-30, 30), rng.uniform(-300, 300),
                 rng.uniform(-10, 10))
            u = (rng.uniform(-170, 170), rng.uniform(-170, 170), rng.uniform(-5, 5))
            got = C.plant_step("pmsm", params, dt, substeps, x, u)
            assert got == fast(x, u)  # the same operations: the same bits
            ref = pmsm.step(x, u, p, dt, substeps)  # RK4 over derivatives()
            for a, b in zip(got, ref, strict=True):
                assert a == pytest.approx(b, rel=1e-12, abs=1e-12)


@needs_compiled
def test_compiled_srm_step_is_the_python_step_with_currents_reaching_zero_in_a_step() -> None:
    p = SrmParams()
    rng = random.Random(2)
    params = engine.plant_params("srm", p)
    dt, substeps = 1e-4, 4
    fast = srm.make_stepper(p, dt, substeps)
    crossings = 0
    for i in range(300):
        # small currents under a negative voltage: the diodes clamp them inside the step
        small = i % 2 == 0
        currents = [rng.uniform(0.0, 0.3) if small else rng.uniform(0, 30) for _ in range(3)]
        volts = [rng.uniform(-300, -100) if small else rng.uniform(-300, 300) for _ in range(3)]
        x = (*currents, rng.uniform(-200, 200), rng.uniform(-7, 7))
        u = (*volts, rng.uniform(-20, 20))
        got = C.plant_step("srm", params, dt, substeps, x, u)
        assert got == fast(x, u)
        ref = srm.step(x, u, p, dt, substeps)
        for a, b in zip(got, ref, strict=True):
            assert a == pytest.approx(b, rel=1e-12, abs=1e-12)
        crossings += sum(1 for k in range(3) if x[k] > 0 and got[k] == 0.0)
    assert crossings > 50  # the hard case was in it


# ----------------------------------------------------------------------------- codecs


def _random_values(codec: Any, rng: random.Random) -> tuple[float, ...]:
    out = []
    for s in codec.layouts:
        raw = rng.randrange(1 << s.length) - ((1 << (s.length - 1)) if s.signed else 0)
        v = raw * s.scale + s.offset
        out.append(min(max(v, s.minimum), s.maximum))
    return tuple(out)


@needs_compiled
@pytest.mark.parametrize("frame_format", ["classic", "fd"])
def test_c_codecs_are_the_python_codecs(frame_format: str) -> None:
    proto = Protocol(3, frame_format=frame_format)
    rng = random.Random(3)
    for codec in proto.codecs.values():
        lay = layout(codec)
        for _ in range(200):
            values = _random_values(codec, rng)
            counter = rng.randrange(15)
            payload = [v for n, v in zip(codec.signal_names, values, strict=True)
                       if n not in ("E2E_CRC", "E2E_Counter")]
            want = bytes(codec.pack(counter, *payload))
            assert C.codec_pack(lay, counter, values) == want, codec.name
            assert C.codec_check(lay, want) == codec.check(want)
        bad = bytearray(want)
        bad[0] ^= 0x55
        assert C.codec_check(lay, bytes(bad)) == ("wrong_crc", None)
        assert C.codec_check(lay, want[:-1]) == ("wrong_length", None)


# ----------------------------------------------------------------------------- runs


def _run(out: Path, scenario: str, engine_name: str, *sets: str) -> dict[str, Any]:
    env = {**os.environ, "DRIVE_HIL_ENGINE": engine_name}
    cmd = [sys.executable, "-m", "drive_hil.cli", "run", scenario, "--out", str(out),
           "--no-plots", "--quiet"]
    for s in sets:
        cmd += ["--set", s]
    r = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    rep = json.loads((out / "report.json").read_text())
    rep["_exit"], rep["_out"] = r.returncode, r.stdout + r.stderr
    return rep


@needs_compiled
@needs_netns
@pytest.mark.netns
@pytest.mark.parametrize(("scenario", "duration"), [("pmsm_seed", 0.2), ("srm_trapezoid", 0.1)])
def test_both_engines_give_the_same_lockstep_run(tmp_path: Path, scenario: str,
                                                 duration: float) -> None:
    reps = {e: _run(tmp_path / e, scenario, e, f"run.duration_s={duration}")
            for e in ("compiled", "python")}
    assert reps["compiled"]["emulator"]["engine"]["name"] == "compiled"
    assert reps["python"]["emulator"]["engine"]["name"] == "python"
    a, b = (np.load(tmp_path / e / "trace.npz") for e in ("compiled", "python"))
    assert a.files == b.files
    for col in a.files:
        np.testing.assert_allclose(a[col], b[col], rtol=1e-12, atol=0, err_msg=col)
    ca, cb = (reps[e] for e in ("compiled", "python"))
    assert ca["passed"] == cb["passed"] and ca["_exit"] == cb["_exit"]
    assert ca["cycles"] == cb["cycles"]
    for x, y in zip(ca["criteria"], cb["criteria"], strict=True):
        assert x["name"] == y["name"] and x["passed"] == y["passed"]
        if x["value"] is not None:
            assert x["value"] == pytest.approx(y["value"], rel=1e-9, abs=1e-12), x["name"]


@needs_netns
@pytest.mark.netns
@pytest.mark.parametrize("engine_name", ["compiled", "python"])
def test_a_stalled_emulator_is_the_rigs_verdict_and_keeps_wall_time(tmp_path: Path,
                                                                    engine_name: str) -> None:
    if engine_name == "compiled" and C is None:
        pytest.skip("the compiled engine is not built here")
    env = {**os.environ, "DRIVE_HIL_ENGINE": engine_name}
    r = subprocess.run([*netns.unshare_argv(), sys.executable, "-m", "tests.netns_runs",
                        "overrun", str(tmp_path)], capture_output=True, text=True, timeout=300,
                       cwd=ROOT, env=env)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    seen = json.loads(r.stdout.strip().splitlines()[-1])
    rep = json.loads((tmp_path / "report.json").read_text())
    emu = rep["emulator"]
    assert emu["engine"]["name"] == engine_name
    # 50 ms at 2 kHz: about 100 periods the rig could not serve (the stop lands a little
    # after the sleep starts), each one counted
    o = emu["overrun"]
    assert o["periods"] >= 95 and o["periods"] >= o["worst_late_us"] // 500, o
    assert rep["ended_by"] == "rig_overrun" and seen["exit"] == 3 == rep["exit_status"]
    assert rep["failed_side"] == "rig"
    assert any(p.startswith("rig: the emulator could not hold 2 kHz") for p in rep["problems"])
    assert not [p for p in rep["problems"] if p.startswith("controller:")], rep["problems"]
    # simulated time stayed on wall time: the whole run simulated, in its own wall time
    assert rep["cycles"] == 4000
    trace = np.load(tmp_path / "trace.npz")
    assert trace["t"].size == 4000
    np.testing.assert_allclose(np.diff(trace["t"]), 5e-4, rtol=1e-9)
    assert abs(emu["loop_wall_time_s"] - emu["sim_time_s"]) < 0.05
    # the controller never missed a sample the rig did not publish
    assert emu["commands"]["emulator_misses"] >= 1


def test_a_wrong_engine_name_is_one_line_and_exit_2(tmp_path: Path) -> None:
    env = {**os.environ, "DRIVE_HIL_ENGINE": "turbo"}
    r = subprocess.run([sys.executable, "-m", "drive_hil.cli", "run", "pmsm_seed", "--out",
                        str(tmp_path), "--no-plots"], cwd=ROOT, env=env, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 2
    (line,) = r.stderr.strip().splitlines()
    assert "DRIVE_HIL_ENGINE='turbo' is not one of auto, compiled, python" in line


def test_the_timer_floor_measures_something() -> None:
    floor = engine.timer_floor(1000.0, 0.05)
    assert floor["ticks"] == 50 and 0 <= floor["late"] <= 50
    assert floor["loop"] == ("compiled" if C is not None else "python")
    assert math.isfinite(floor["worst_late_us"])


# ----------------------------------------------------------------------------- echo windows


def test_an_echo_delayed_past_thousands_of_frames_is_still_the_nodes_own() -> None:
    """The own-echo window is bounded by time, not by count: a loaded host delays echoes
    (here 5000 frames behind), it does not make them someone else's."""
    from drive_hil.wire.frames import SentFrames

    sent = SentFrames()
    frames = [(0x200, i.to_bytes(8, "little")) for i in range(5000)]
    for fid, data in frames:
        sent.add(fid, data)
    assert all(sent.sent(fid, data) for fid, data in frames)  # in order, however late
    assert not sent.sent(0x200, (7).to_bytes(8, "little"))  # each echo is taken once
    assert not sent.sent(0x200, b"\xff" * 8)  # never sent: another sender's


@needs_netns
@pytest.mark.netns
@pytest.mark.slow
def test_beside_two_burners_latency_stays_within_the_run_and_no_echo_is_a_second_sender(
        tmp_path: Path) -> None:
    burners = [subprocess.Popen([sys.executable, "-c", "while 1: pass"]) for _ in range(2)]
    try:
        rep = _run(tmp_path, "pmsm_realtime", os.environ.get("DRIVE_HIL_ENGINE", "auto"),
                   "run.duration_s=1", "run.control_period_s=2e-4",
                   "criteria.miss_rate=1", "criteria.safe_state_allowed=true",
                   "plant.max_current_a=65", "run.max_overrun_rate=1")
    finally:
        for p in burners:
            p.kill()
            p.wait()
    assert rep["cycles"] == 5000, rep["_out"][-2000:]
    assert rep["latency_us"]["max"] <= rep["wall_time_s"] * 1e6
    assert rep["emulator"]["rx_counters"]["foreign_sender"] == 0
    assert rep["controller"]["rx_rejected"]["foreign_sender"] == 0
    assert not [p for p in rep["problems"] if "another sender" in p], rep["problems"]
