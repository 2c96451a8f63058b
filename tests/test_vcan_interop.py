"""On real SocketCAN (vcan0): a controller written in C, can-utils, drive-hil vcan.

Runs natively where vcan0 is up and inside the VM in CI (tests/test_vm_socketcan.py).
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from drive_hil import cli
from drive_hil.wire.bus import resolve_auto, socketcan_up

ROOT = Path(__file__).resolve().parent.parent
pytestmark = [pytest.mark.vcan,
              pytest.mark.skipif(not socketcan_up("vcan0"), reason="vcan0 is not up here")]


def _need(*tools: str) -> None:
    missing = [t for t in tools if not shutil.which(t)]
    if missing:
        pytest.skip(f"missing: {', '.join(missing)}")


def _emulator_frames(out: Path) -> int:
    """Frames on the bus during the emulator's run, by its own counts (sent and received)."""
    try:
        emu = json.loads((out / "report.json").read_text())["emulator"]
    except (OSError, ValueError, KeyError):
        return 0
    return int(emu["frames"]["tx"]) + int(emu["frames"]["rx"])


def build_c_controller(build: Path) -> Path:
    """examples/c_controller, its frame layout generated from the DBC by cantools."""
    cantools = Path(sys.executable).parent / "cantools"
    subprocess.run(["make", "-C", str(ROOT / "examples" / "c_controller"), f"BUILD={build}",
                    f"CANTOOLS={cantools}"], check=True, capture_output=True, timeout=300)
    return build / "c_controller"


@pytest.mark.timeout(900)
def test_c_controller_can_utils_and_injection(tmp_path: Path) -> None:
    _need("candump", "cansend")
    # built beforehand where the test runs in an emulated VM (tests/vm_suite.py: the same
    # files and compiler on the host, two and a half minutes less of emulated CPU)
    prebuilt = os.environ.get("DRIVE_HIL_C_CONTROLLER")
    if prebuilt:
        c_controller = Path(prebuilt)
    else:
        _need("cc", "make")
        c_controller = build_c_controller(tmp_path / "build")
    out = tmp_path / "run"
    log = tmp_path / "candump.log"
    with log.open("w") as logf:
        line_buffered = ["stdbuf", "-oL"] if shutil.which("stdbuf") else []
        # candump is a third party outside the loop: in an emulated VM the compiled lockstep
        # loop outpaces its line-by-line writing, so it gets a receive buffer that holds the
        # whole run (15000 frames of about 1 kB of socket memory each, with room for a loaded
        # host), and the loop a blocking receive that leaves it the CPU
        dump = subprocess.Popen([*line_buffered, "candump", "-L", "-r", str(64 << 20), "vcan0"],
                                stdout=logf)
        emu = subprocess.Popen(
            [sys.executable, "-m", "drive_hil.cli", "emulator", "scenarios/pmsm_seed.toml", "--bus",
             "socketcan:vcan0", "--out", str(out), "--report",
             "--set", "criteria.estimate_rel_error=inf", "--set", "run.busy_poll_us=0"],
            cwd=ROOT)
        ctrl = subprocess.Popen([str(c_controller), "vcan0"],
                                stdout=subprocess.PIPE, text=True)
        # wait until the emulator runs (its sensor frames are in the log; in the VM, starting
        # Python takes a while), then put foreign frames on the bus
        deadline = time.monotonic() + 300
        while " 210#" not in log.read_text() and time.monotonic() < deadline:
            time.sleep(0.2)
        time.sleep(0.5)
        # foreign frames on the bus: an unknown id, a command of the wrong length, a command
        # with a bad CRC; the emulator counts them and goes on
        for frame in ("555#0102", "100#0011", "100#0011223344556677"):
            subprocess.run(["cansend", "vcan0", frame], check=True, timeout=10)
        emu_rc = emu.wait(timeout=800)
        ctrl_out, _ = ctrl.communicate(timeout=60)
        # candump may lag the run on a loaded host: it is stopped once its log holds the
        # run's frames (the emulator's count), or has stopped growing for 20 s
        want = _emulator_frames(out)
        last, still_since = -1, time.monotonic()
        while time.monotonic() - still_since < 20:
            lines = log.read_text().count("\n")
            if lines >= want:
                break
            if lines != last:
                last, still_since = lines, time.monotonic()
            time.sleep(0.2)
        dump.terminate()
        dump.wait(timeout=10)
    assert emu_rc == 0, (out / "report.json").read_text() if (out / "report.json").exists() else ""
    assert ctrl.returncode == 0 and "FINISHED" in ctrl_out
    rep = json.loads((out / "report.json").read_text())
    assert rep["passed"] is True and rep["controller"] is None
    assert rep["tracking"]["speed_final_error_rpm"] < 1.0
    assert rep["tracking"]["i_d_final_error_a"] < 0.05
    for k in ("p50", "p99", "max"):
        assert rep["latency_us"][k] > 0  # the C controller's latency, on the emulator's clock
    rx = rep["emulator"]["rx_counters"]
    assert rx["unknown_id"] >= 1 and rx["wrong_length"] >= 1 and rx["wrong_crc"] >= 1
    # the candump -L log reads with python-can and decodes with cantools (its first frames:
    # decoding all 15000 takes minutes of emulated CPU), and analyzes with drive-hil
    import can
    import cantools

    db = cantools.database.load_file(str(ROOT / "dbc" / "drive.dbc"))
    decoded = set()
    with can.CanutilsLogReader(str(log)) as reader:
        for i, msg in enumerate(reader):
            if i == 2000:
                break
            try:
                db.decode_message(msg.arbitration_id, msg.data, decode_choices=False)
            except (KeyError, cantools.database.DecodeError):  # the injected unknown ID
                continue  # and the injected short command
            decoded.add(db.get_message_by_frame_id(msg.arbitration_id).name)
    assert {"VoltageCommand", "EncoderSample", "PhaseCurrents"} <= decoded
    # in this process: a Python start costs most of a minute in the emulated VM
    with contextlib.redirect_stdout(io.StringIO()) as printed:
        assert cli.main(["analyze", str(log), "--json"]) == 0
    res = json.loads(printed.getvalue())
    assert res["frames"] >= 3 * rep["cycles"]
    cmd = res["messages"]["VoltageCommand"]
    # the injected bad CRC and the injected short frame both fail E2E; the short one is
    # also counted as a wrong length
    assert cmd["e2e"]["WRONGCRC"] == 2 and cmd["wrong_length"] == 1
    assert res["unknown_ids"].get("0x555") == 1


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root")
def test_drive_hil_vcan_up_and_down() -> None:
    # the command in this process (a Python start costs most of a minute in the emulated VM)
    assert cli.main(["vcan", "up", "--name", "vcan7"]) == 0
    assert socketcan_up("vcan7")
    assert cli.main(["vcan", "down", "--name", "vcan7"]) == 0
    assert not Path("/sys/class/net/vcan7").exists()


def test_auto_takes_vcan0_where_it_is_up() -> None:
    assert str(resolve_auto()) == "socketcan:vcan0"
